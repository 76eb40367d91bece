"""MCAP recordings of trials: `writer` writes chunk files, `reader` reads them back.
The two never import each other; both take their names from `pipeline.schema`."""
