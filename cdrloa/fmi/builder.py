"""Builds co-simulation FMUs (FMI 2.0 or 3.0) from the C sources in ``fmu_build/``.

Every FMU is the model-agnostic glue of ``fmu_build/glue/`` plus one model, described by a
:class:`ModelSpec`: its C files, found in a model folder (``fmu_build/vessel/`` for
:data:`VESSEL`) and in extra directories such as a folder of generated code. The model
description is written by ``fmu_build/tools/describe.c`` from the same variable table the binary
is compiled with, so the two cannot disagree. The FMU ships every compiled source and header in
one flat ``sources/`` folder (with the FMI headers) so ``fmpy.build.build_platform_binary`` can
rebuild it elsewhere.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import fmpy

from ..util import resources
from ..util.resources import REPO_ROOT

# the checkout's fmu_build/, or the wheel's copy of it (cdrloa/_data/fmu_build) when installed
DEFAULT_SOURCE_DIR = resources.resource_dir("fmu_build")

logger = logging.getLogger(__name__)

GLUE_SOURCES = ("glue.c",)
GLUE_HEADERS = ("glue.h", "model_interface.h")
FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
# hidden visibility: only the FMI functions (marked for export by the FMI headers) leave the
# library, never a model's own globals such as a generated network's weight tables
BASE_FLAGS = ("-std=c99", "-O2", "-fPIC", "-Wall", "-Wextra", "-fvisibility=hidden")
SANITIZER_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-g", "-O1")

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_DEFINE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(=.*)?")


class BuildError(RuntimeError):
    """The FMU could not be built; the message says what is missing or what failed."""


@dataclass(frozen=True)
class ModelSpec:
    """One model the glue can be built with.

    ``sources`` and ``headers`` are bare file names (the FMU's ``sources/`` folder is flat),
    looked up first in ``folder`` and then in each of ``extra_dirs``; the first match wins.
    ``folder`` is relative to the build's ``source_dir`` (``fmu_build/``) unless absolute.
    ``defines`` ("NAME" or "NAME=VALUE") reach the compiler as ``-D`` and, for FMI 3, the
    ``buildDescription.xml`` of a rebuild from ``sources/`` (FMI 2 has no place for them, so
    an FMI 2 rebuild uses the sources' own defaults). ``cflags`` go to the compiler only.
    """

    identifier: str  # modelIdentifier: names the library; must equal MODEL.model_identifier
    sources: tuple[str, ...]
    headers: tuple[str, ...] = ()
    folder: str | os.PathLike | None = None
    extra_dirs: tuple[str | os.PathLike, ...] = ()
    defines: tuple[str, ...] = ()
    cflags: tuple[str, ...] = ()
    output_name: str = ""  # default FMU file name; "" means f"{identifier}.fmu"

    def __post_init__(self):
        if not _IDENTIFIER.fullmatch(self.identifier):
            raise ValueError(f"model identifier {self.identifier!r} is not a C identifier")
        if not self.sources:
            raise ValueError(f"model {self.identifier} lists no source files")
        for name in (*self.sources, *self.headers):
            if Path(name).name != name or not name.endswith((".c", ".h")):
                raise ValueError(f"{name!r} must be a bare .c or .h file name")
        for define in self.defines:
            if not _DEFINE.fullmatch(define):
                raise ValueError(f"define {define!r} must be NAME or NAME=VALUE")

    @property
    def default_output(self) -> str:
        return self.output_name or f"{self.identifier}.fmu"

    def search_dirs(self, source_dir: Path) -> tuple[Path, ...]:
        """Where this model's files are looked up, in order."""
        folder = (Path(source_dir) / self.folder,) if self.folder is not None else ()
        return (*folder, *(Path(d) for d in self.extra_dirs))


VESSEL = ModelSpec(
    identifier="Vessel",
    sources=("vessel.c", "vessel_binding.c"),
    headers=("vessel.h",),
    folder="vessel",
    output_name="Vessel.fmu",
)
MODEL_IDENTIFIER = VESSEL.identifier
DEFAULT_OUTPUT = Path("build") / VESSEL.default_output


@dataclass(frozen=True)
class BuildOptions:
    fmi_version: int = 2
    sanitize: bool = False  # AddressSanitizer + UBSan instrumentation, for tests
    source_dir: Path = DEFAULT_SOURCE_DIR  # holds glue/, tools/ and the model folders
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


def _fmi_sources(version: int, model: ModelSpec) -> tuple[str, ...]:
    return (*GLUE_SOURCES, f"fmi{version}Functions.c", *model.sources)


def _locate(name: str, dirs: tuple[Path, ...]) -> Path:
    for directory in dirs:
        path = directory / name
        if path.is_file():
            return path
    raise BuildError(f"source file {name} not found under {' or '.join(map(str, dirs))}")


def _stage_sources(
    staged: Path, version: int, model: ModelSpec, source_dir: Path
) -> tuple[str, ...]:
    """Copies everything the FMU compiles and ships into the flat ``staged`` folder."""
    glue_files = (*GLUE_SOURCES, f"fmi{version}Functions.c", *GLUE_HEADERS)
    model_files = (*model.sources, *model.headers)
    names = (*glue_files, *model_files, *FMI_HEADERS[version])
    clashes = sorted({n for n in names if names.count(n) > 1})
    if clashes:
        raise BuildError(f"file names {clashes} occur twice in sources/ of {model.identifier}")
    for name in glue_files:
        shutil.copy2(_locate(name, (source_dir / "glue",)), staged / name)
    for name in model_files:
        shutil.copy2(_locate(name, model.search_dirs(source_dir)), staged / name)
    for name in FMI_HEADERS[version]:
        shutil.copy2(fmi_header_dir() / name, staged / name)
    return _fmi_sources(version, model)


def _run(cmd: list[str], what: str, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if result.returncode != 0:
        raise BuildError(f"{what} failed ({' '.join(cmd)}):\n{result.stderr.strip()}")
    return result


def _binary_dir(version: int) -> str:
    return fmpy.platform if version == 2 else fmpy.platform_tuple


def _compile_describe(
    compiler: str, tmp: Path, staged: Path, model: ModelSpec, source_dir: Path
) -> Path:
    """The model-description generator, linked with the model's variable table."""
    describe = tmp / "describe"
    _run(
        [
            compiler,
            "-std=c99",
            "-O0",
            *(f"-D{d}" for d in model.defines),
            *model.cflags,
            f"-I{staged}",
            str(source_dir / "tools" / "describe.c"),
            *(str(staged / s) for s in (*GLUE_SOURCES, *model.sources)),
            "-o",
            str(describe),
            "-lm",
        ],
        "compiling the model-description generator",
    )
    return describe


def _write_descriptions(
    describe: Path, staged: Path, sources: tuple[str, ...], version: int, model: ModelSpec
) -> str:
    """modelDescription.xml (returned) and, for FMI 3, sources/buildDescription.xml."""
    args = ["2", *sources] if version == 2 else ["3"]
    model_description = _run([str(describe), *args], "writing modelDescription.xml").stdout
    if version == 3:
        defines = (f"-D{d}" for d in model.defines)
        build = _run([str(describe), "build", *sources, *defines], "buildDescription").stdout
        (staged / "buildDescription.xml").write_text(build)
    found = re.search(r'modelIdentifier="([^"]*)"', model_description)
    if not found or found.group(1) != model.identifier:
        raise BuildError(
            f"ModelSpec identifier {model.identifier!r} does not match the compiled model's "
            f"MODEL.model_identifier {found.group(1) if found else None!r}"
        )
    return model_description


def build_fmu(
    output: str | os.PathLike | None = None,
    options: BuildOptions | None = None,
    model: ModelSpec = VESSEL,
) -> Path:
    """Compiles and packs ``model`` (the vessel by default) into an FMU; returns its path.

    ``output`` defaults to ``build/<model.default_output>``. The file is replaced atomically, so
    a failed or concurrent build never leaves a partial FMU behind.
    """
    options = options or BuildOptions()
    if options.fmi_version not in (2, 3):
        raise BuildError(f"fmi_version must be 2 or 3, got {options.fmi_version!r}")
    version = options.fmi_version
    compiler = find_compiler(options.compiler)
    source_dir = Path(options.source_dir).resolve()
    output = Path(output) if output is not None else Path("build") / model.default_output
    output.parent.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory(prefix="cdrloa-fmu-") as tmp:
        tmp = Path(tmp)
        staged = tmp / "sources"
        staged.mkdir()
        # one flat sources/ folder: what we compile is exactly what the FMU ships
        sources = _stage_sources(staged, version, model, source_dir)
        describe = _compile_describe(compiler, tmp, staged, model, source_dir)
        model_description = _write_descriptions(describe, staged, sources, version, model)

        library = tmp / f"{model.identifier}{fmpy.sharedLibraryExtension}"
        flags = [*BASE_FLAGS, *(SANITIZER_FLAGS if options.sanitize else ())]
        _run(
            [
                compiler,
                *flags,
                *(f"-D{d}" for d in model.defines),
                *model.cflags,
                "-shared",
                f"-I{staged}",
                *(str(staged / s) for s in sources),
                "-o",
                str(library),
                "-lm",
            ],
            f"compiling the FMI {version}.0 binary",
        )

        # a temp file beside the target, then a replace: concurrent builds never see a
        # partial FMU (the mode is what the umask gives, as for any new file)
        from ..util.atomic import atomic_open

        with atomic_open(output, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as fmu:
            fmu.writestr("modelDescription.xml", model_description)
            fmu.write(library, f"binaries/{_binary_dir(version)}/{library.name}")
            for path in sorted(staged.iterdir()):
                fmu.write(path, f"sources/{path.name}")
    return output


def default_fmu_path(fmi_version: int = 2, model: ModelSpec = VESSEL) -> Path:
    """Where the library keeps its own build of a model's FMU: in a checkout,
    ``build/Vessel.fmu`` for FMI 2 and ``build/Vessel3.fmu`` for FMI 3; when installed,
    the same names in the user cache (``resources.cache_dir()``, e.g. ``~/.cache/cdrloa``),
    under ``fmu/<digest>/``, the digest a hash of the sources, so each version of the sources
    gets its own build and an upgrade never uses a stale one."""
    name = Path(model.default_output)
    if fmi_version != 2:
        name = name.with_stem(f"{name.stem}{fmi_version}")
    if resources.in_checkout():
        return REPO_ROOT / "build" / name.name
    return resources.cache_dir() / "fmu" / _source_digest(fmi_version, model) / name.name


def _source_files(model: ModelSpec) -> list[Path]:
    """Every file the build of ``model`` may read: fmu_build/ and the model's extra dirs."""
    dirs = dict.fromkeys(
        Path(d) for d in (DEFAULT_SOURCE_DIR, *model.search_dirs(DEFAULT_SOURCE_DIR))
    )
    files = sorted(p for d in dirs if d.is_dir() for p in d.rglob("*") if p.is_file())
    if not any(p.name == GLUE_SOURCES[0] for p in files):
        raise BuildError(
            f"the C sources of the FMUs (glue/{GLUE_SOURCES[0]} and the model folders) are not "
            f"found in {DEFAULT_SOURCE_DIR}; an installed cdrloa ships them as package data "
            "(cdrloa/_data/fmu_build): reinstall it from a wheel built by setup.py"
        )
    return files


def _source_digest(fmi_version: int, model: ModelSpec) -> str:
    digest = hashlib.sha256()
    for part in (fmi_version, model.identifier, model.defines, model.cflags, fmpy.__version__):
        digest.update(repr(part).encode() + b"\0")
    for path in _source_files(model):
        where = (
            path.relative_to(DEFAULT_SOURCE_DIR)
            if path.is_relative_to(DEFAULT_SOURCE_DIR)
            else path
        )
        digest.update(where.as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def ensure_fmu(fmi_version: int = 2, model: ModelSpec = VESSEL) -> Path:
    """The library's own FMU (:func:`default_fmu_path`), built when missing: in a checkout also
    rebuilt when older than any file in fmu_build/ or in the model's extra directories;
    installed, a change of the sources changes the cache path. Building compiles C (a C
    compiler must be on PATH; about a second) and says so in an INFO log line."""
    path = default_fmu_path(fmi_version, model)
    if path.is_file():
        if not resources.in_checkout():  # the path is keyed by the sources' hash
            return path
        newest_source = max(p.stat().st_mtime for p in _source_files(model))
        if path.stat().st_mtime >= newest_source:
            return path
    logger.info(
        "building %s (FMI %d.0) from the C sources in %s", path, fmi_version, DEFAULT_SOURCE_DIR
    )
    return build_fmu(
        path, BuildOptions(fmi_version=fmi_version, source_dir=DEFAULT_SOURCE_DIR), model
    )
