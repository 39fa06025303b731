"""An exported policy without torch: ``metadata`` (``PolicyMetadata``, the contract a
``policy.onnx`` and a ``Controller.fmu`` carry) and ``onnx_policy`` (``OnnxPolicy``, the policy
run by onnxruntime). The names load on first use."""

from __future__ import annotations

_ONNX = ("OnnxPolicy", "PolicyFileError", "PolicyInputError")
_METADATA = ("PolicyMetadata", "PolicyMetadataError", "read_controller_metadata")
__all__ = [*_ONNX, *_METADATA]


def __getattr__(name: str):
    if name in _ONNX:
        from . import onnx_policy as module
    elif name in _METADATA:
        from . import metadata as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(module, name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
