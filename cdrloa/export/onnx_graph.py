"""The Q-network as ONNX: raw frames in (normalisation is inside the graph), Q-values out.

Exporter: torch's TorchScript exporter (``dynamo=False``) at opset 17. It gives a plain graph
of MatMul/Gemm/Slice/Concat/ReduceMean nodes that ``emx-onnx-cgen`` turns into heap-free C99;
the dynamo exporter would need ``onnxscript`` and lifts the graph to opset 18 for ReduceMean,
for no gain here. The batch dimension is dynamic (``batch``) for batched validation.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from ..policy import contract
from ..policy.metadata import PolicyMetadata
from ..policy.onnx_policy import INPUT_NAME, OUTPUT_NAME
from ..util.atomic import atomic_open

OPSET = 17


def export_onnx(net: torch.nn.Module, metadata: PolicyMetadata, path: str | Path) -> Path:
    """Writes ``path`` atomically; the model passes ``onnx.checker`` with ``full_check``."""
    net = net.eval()
    example = torch.zeros((1, *metadata.obs_shape), dtype=torch.float32)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript exporter: on purpose
        torch.onnx.export(
            net,
            (example,),
            buffer,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load_from_string(buffer.getvalue())
    model.doc_string = (
        f"CDRLOA obstacle-avoidance Q-network ({metadata.obs_mode} observation, run "
        f"{metadata.run_name}); greedy action = argmax(q_values). See metadata_props cdrloa.*"
    )
    for key, value in metadata.to_props().items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    # the network's own record of what it was trained with (contract.TRAINED_KEY)
    entry = model.graph.metadata_props.add()
    entry.key = contract.TRAINED_KEY
    entry.value = json.dumps(contract.trained_record(metadata.document()))
    onnx.checker.check_model(model, full_check=True)
    with atomic_open(path, "wb") as f:
        f.write(model.SerializeToString())
    return Path(path)


def torch_q_values(net: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    """The network's own Q-values for a batch, the reference the exported files are held to."""
    with torch.inference_mode():
        return net.eval()(torch.from_numpy(np.ascontiguousarray(obs, np.float32))).numpy()
