# One top-level key per stage; dvc.yaml lists exactly the keys each stage reads.
simulate: {}
ingest: {}
tabulate: {}
learn: {}
explain: {}
sim2real: {}
review: {}
