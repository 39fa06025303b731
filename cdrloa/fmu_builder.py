"""Builds the vessel co-simulation FMU (FMI 2.0 or 3.0) from the C sources in ``fmu_build/``.

The model description is written by ``fmu_build/tools/describe.c`` from the same variable table
the binary is compiled with, so the two cannot disagree. The FMU ships its ``sources/`` (with
the FMI headers) so ``fmpy.build.build_platform_binary`` can rebuild it elsewhere.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import fmpy

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SOURCE_DIR = REPO_ROOT / "fmu_build"
DEFAULT_OUTPUT = Path("build") / "Vessel.fmu"
MODEL_IDENTIFIER = "Vessel"

GLUE_SOURCES = ("glue.c",)
MODEL_SOURCES = ("vessel.c", "vessel_binding.c")
HEADERS = ("glue.h", "model_interface.h", "vessel.h")
FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
BASE_FLAGS = ("-std=c99", "-O2", "-fPIC", "-Wall", "-Wextra", "-fvisibility=hidden")
SANITIZER_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-g", "-O1")


class BuildError(RuntimeError):
    """The FMU could not be built; the message says what is missing or what failed."""


@dataclass(frozen=True)
class BuildOptions:
    fmi_version: int = 2
    sanitize: bool = False  # AddressSanitizer + UBSan instrumentation, for tests
    source_dir: Path = DEFAULT_SOURCE_DIR
    compiler: str | None = None  # default: $CC, then cc, gcc, clang


def find_compiler(explicit: str | None = None) -> str:
    candidates = [explicit] if explicit else [os.environ.get("CC"), "cc", "gcc", "clang"]
    for name in candidates:
        if name and shutil.which(name):
            return shutil.which(name)
    tried = ", ".join(c for c in candidates if c)
    raise BuildError(
        f"no C compiler found (tried {tried}); install gcc or clang, or set CC to its path"
    )


def fmi_header_dir() -> Path:
    """The official FMI headers as installed with fmpy (never edited here)."""
    path = Path(fmpy.__file__).parent / "c-code"
    if not (path / "fmi2Functions.h").is_file():
        raise BuildError(f"FMI headers not found in {path}; reinstall fmpy")
    return path


def _fmi_sources(version: int) -> tuple[str, ...]:
    return (*GLUE_SOURCES, f"fmi{version}Functions.c", *MODEL_SOURCES)


def _locate(source_dir: Path, name: str) -> Path:
    for sub in ("glue", "src"):
        path = source_dir / sub / name
        if path.is_file():
            return path
    raise BuildError(f"source file {name} not found under {source_dir}/glue or {source_dir}/src")


def _run(cmd: list[str], what: str, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if result.returncode != 0:
        raise BuildError(f"{what} failed ({' '.join(cmd)}):\n{result.stderr.strip()}")
    return result


def _binary_dir(version: int) -> str:
    return fmpy.platform if version == 2 else fmpy.platform_tuple


def build_fmu(
    output: str | os.PathLike = DEFAULT_OUTPUT, options: BuildOptions | None = None
) -> Path:
    """Compiles and packs the FMU; returns its path. The file is replaced atomically."""
    options = options or BuildOptions()
    if options.fmi_version not in (2, 3):
        raise BuildError(f"fmi_version must be 2 or 3, got {options.fmi_version!r}")
    version = options.fmi_version
    compiler = find_compiler(options.compiler)
    headers = fmi_header_dir()
    source_dir = Path(options.source_dir).resolve()
    sources = _fmi_sources(version)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory(prefix="cdrloa-fmu-") as tmp:
        tmp = Path(tmp)
        staged = tmp / "sources"
        staged.mkdir()
        # one flat sources/ folder: what we compile is exactly what the FMU ships
        for name in (*sources, *HEADERS):
            shutil.copy2(_locate(source_dir, name), staged / name)
        for name in FMI_HEADERS[version]:
            shutil.copy2(headers / name, staged / name)

        describe = tmp / "describe"
        _run(
            [
                compiler,
                "-std=c99",
                "-O0",
                f"-I{staged}",
                str(source_dir / "tools" / "describe.c"),
                *(str(staged / s) for s in MODEL_SOURCES),
                "-o",
                str(describe),
                "-lm",
            ],
            "compiling the model-description generator",
        )
        args = ["2", *sources] if version == 2 else ["3"]
        model_description = _run([str(describe), *args], "writing modelDescription.xml").stdout
        if version == 3:
            build_description = _run([str(describe), "build", *sources], "buildDescription").stdout
            (staged / "buildDescription.xml").write_text(build_description)

        library = tmp / f"{MODEL_IDENTIFIER}{fmpy.sharedLibraryExtension}"
        flags = [*BASE_FLAGS, *(SANITIZER_FLAGS if options.sanitize else ())]
        _run(
            [
                compiler,
                *flags,
                "-shared",
                f"-I{staged}",
                *(str(staged / s) for s in sources),
                "-o",
                str(library),
                "-lm",
            ],
            f"compiling the FMI {version}.0 binary",
        )

        # unique temp name in the target folder: concurrent builds never see a partial FMU
        fd, partial = tempfile.mkstemp(
            prefix=f".{output.name}.", suffix=".partial", dir=output.parent
        )
        os.close(fd)
        try:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as fmu:
                fmu.writestr("modelDescription.xml", model_description)
                fmu.write(library, f"binaries/{_binary_dir(version)}/{library.name}")
                for path in sorted(staged.iterdir()):
                    fmu.write(path, f"sources/{path.name}")
            os.chmod(partial, 0o644)  # mkstemp makes it 0600; an FMU is meant to be shared
            os.replace(partial, output)
        except BaseException:
            Path(partial).unlink(missing_ok=True)
            raise
    return output


def default_fmu_path(fmi_version: int = 2) -> Path:
    """Where the library keeps its own build of the FMU (inside this checkout)."""
    return REPO_ROOT / "build" / ("Vessel.fmu" if fmi_version == 2 else "Vessel3.fmu")


def ensure_fmu(fmi_version: int = 2) -> Path:
    """The library's own FMU, (re)built when missing or older than any file in fmu_build/."""
    path = default_fmu_path(fmi_version)
    newest_source = max(p.stat().st_mtime for p in DEFAULT_SOURCE_DIR.rglob("*") if p.is_file())
    if path.is_file() and path.stat().st_mtime >= newest_source:
        return path
    return build_fmu(path, BuildOptions(fmi_version=fmi_version))
