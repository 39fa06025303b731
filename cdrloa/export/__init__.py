"""Export a trained run for deployment: ``policy.onnx`` (the one exported artefact), C generated
from it with a runtime (``c/``), and a controller FMU (``Controller.fmu``) built from that C.

``cdrloa export RUN_DIR --out DIR`` on the command line; ``export(run_dir, out_dir)`` here.
Several run directories (or ``RUN/last_policy.pt`` files) export as one Q-mean ensemble.
"""

from .errors import ExportError
from .pipeline import ExportResult, export

__all__ = ["ExportError", "ExportResult", "export"]
