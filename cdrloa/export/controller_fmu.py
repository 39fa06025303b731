"""``Controller.fmu``: the generated C policy and its runtime as a co-simulation FMU, built by
the same builder and glue as the vessel (``fmu_build/controller/controller_binding.c`` maps the
runtime onto the glue's variable table). The policy's metadata travels inside it as
``resources/cdrloa_policy.json``, so a master can set up the loop from the FMU alone."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

from ..fmi.builder import BuildError, BuildOptions, ModelSpec, build_fmu
from ..policy.metadata import CONTROLLER_METADATA_RESOURCE, PolicyMetadata
from .c_code import CONFIG_HEADER, RUNTIME_FILES, GeneratedC
from .errors import ExportError


def controller_spec(c: GeneratedC) -> ModelSpec:
    network = next(s for s in c.sources if s.startswith("cdrloa_qnet_"))
    return ModelSpec(
        identifier="Controller",
        sources=("controller_binding.c", network, "cdrloa_policy.c"),
        headers=(*(f for f in RUNTIME_FILES if f.endswith(".h")), CONFIG_HEADER),
        folder="controller",
        extra_dirs=(c.directory,),
        output_name="Controller.fmu",
    )


def build_controller_fmu(
    c: GeneratedC | None,
    metadata: PolicyMetadata,
    output: Path,
    fmi_version: int,
    *,
    sanitize: bool = False,
) -> Path:
    """``output``: the controller FMU of ``c``; ``sanitize``: built with AddressSanitizer +
    UBSan (load it with the ASan runtime preloaded, as for ``cdrloa build-fmu --sanitize``)."""
    if c is None:
        raise ExportError("the controller FMU needs the generated C (c_code=True)")
    partial = output.with_name(f".{output.name}.{os.getpid()}.partial")
    try:
        build_fmu(
            partial,
            BuildOptions(fmi_version=fmi_version, sanitize=sanitize),
            model=controller_spec(c),
        )
        with zipfile.ZipFile(partial, "a", zipfile.ZIP_DEFLATED) as fmu:
            fmu.writestr(CONTROLLER_METADATA_RESOURCE, json.dumps(metadata.to_props(), indent=1))
        os.replace(partial, output)
    except BuildError as exc:
        raise ExportError(f"building {output.name} for run {metadata.run_name}: {exc}") from None
    finally:
        partial.unlink(missing_ok=True)
    return output
