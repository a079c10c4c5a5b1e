"""The trainer's own exception types: problems with the user's input that the CLI prints in one line.

Anything raised as an `AscoreError` is a fault of the input (a dataset, a checkpoint, a model file), not a bug:
`ascore-train` prints its message without a traceback and exits with status 2.
"""


class AscoreError(Exception):
    """A user-facing error; the message must say which file or folder is wrong and why."""


class DatasetError(AscoreError):
    """A dataset folder, image, depth map or pose file that cannot be used."""


class CheckpointError(AscoreError):
    """A checkpoint or cache that is missing or does not match the requested configuration."""


class ExportError(AscoreError):
    """An export that failed its own checks (contract, parity with PyTorch)."""
