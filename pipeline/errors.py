"""Typed errors. Every message names the file, record or row, and what is wrong."""


class WhyfailError(Exception):
    """Base class of every error whyfail raises on purpose (the CLI prints it and exits 2)."""


class SpecError(WhyfailError):
    """A task spec is malformed or a name is not in it."""


class ParamsError(WhyfailError):
    """A params file or command-line parameter is invalid."""


class RecordingError(WhyfailError):
    """An MCAP recording is missing, damaged or inconsistent."""


class SheetError(WhyfailError):
    """An operator sheet failed validation; `problems` lists (line, column, message)."""

    def __init__(self, path, problems):
        self.path = str(path)
        self.problems = list(problems)
        lines = [f"{self.path}: rejected, {len(self.problems)} problem(s); nothing was written"]
        lines += [f"  line {ln}, column {col!r}: {msg}" for ln, col, msg in self.problems]
        super().__init__("\n".join(lines))


class TableError(WhyfailError):
    """A Parquet table does not match its schema or the task spec."""


class ModelError(WhyfailError):
    """Learning failed or a model artifact is invalid."""


class QueryError(WhyfailError):
    """A query (explain, predict) names unknown variables or values."""


class MetricsError(WhyfailError):
    """A metrics file is unreadable or not JSON."""


class SimulationError(WhyfailError):
    """A simulation could not complete (a chunk's worker died more times than allowed)."""


class WorkerDiedError(WhyfailError):
    """A worker process of a parallel stage (explain, tabulate, prevent, sim2real) died, killed
    by a signal or out of memory, more times than its job's retries allow. The command did not
    finish."""


class WorkerError(WhyfailError):
    """A job on a worker process raised an error that could not be sent back as it was."""


class FolderLockedError(WhyfailError):
    """Another run holds the output folder's lock."""


class ReviewError(WhyfailError):
    """The inputs of a review do not fit together (a trial without a row, a bad record)."""
