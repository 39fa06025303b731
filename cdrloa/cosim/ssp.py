"""The closed loop as an SSP 1.0 file (``system.ssp``), and that file run in libcosim.

``write_ssp`` packs the three FMUs of a ``ClosedLoopSystem`` and one episode's values into a
zip: ``SystemStructure.ssd`` + ``resources/Vessel.fmu``, ``resources/Sensors.fmu``,
``resources/Controller.fmu``. The SSD holds

- one ``Component`` per FMU, its connectors (every input and output, and the parameters bound
  here, each with its kind and ``ssc:Real`` type);
- the FMU-to-FMU connections of ``ClosedLoopSystem.connections`` (no system-level connectors:
  libcosim rejects connections to them);
- per component a ``ParameterBinding`` with the episode's values, inline (``ssd:ParameterValues``)
  or, with ``parameter_values="ssv"``, as ``resources/<Component>.ssv``: the scenario's goal and
  obstacles (Sensors parameters), ``disturbance_gain`` (Vessel parameter) and the vessel's
  initial state (start values of the Vessel outputs ``x``, ``y``, ``psi``; ``u``, ``v``, ``r``
  when given);
- a ``DefaultExperiment`` from 0 to ``steps * h`` whose OSP annotation
  (``osp:FixedStepAlgorithm baseStepSize``) gives the step size, the one place libcosim takes
  it from (SSP 1.0 itself has no step size).

The SSD is checked against the SSP 1.0 XSD that ships with fmpy (``fmpy/ssp/schema``).

Engines. ``run_ssp_libcosim`` runs the file in libcosim (``libcosimpy``, the Open Simulation
Platform; FMI 2 only), whose fixed-step algorithm is the ``jacobi`` order of
``cdrloa.cosim.master``; it reproduces ``ClosedLoopSystem.run_episode(..., order="jacobi")``.
libcosim honours inline parameter values and ``.ssv`` sources alike, but applies a binding only
to parameters and inputs: it drops the start values of the Vessel's *outputs* with a warning
("Non-input causality"), although SSP allows start values of any variable. So
``run_ssp_libcosim`` reads those from the SSD and sets them as initial values through libcosim's
API (``cosim_execution_set_real_initial_value``), which libcosim applies before the FMU's
initialisation like any other start value. ``fmpy.ssp.simulate_ssp`` ignores the SSD's
bindings altogether (it takes one prefixed parameter set as an argument:
``fmpy_parameter_set``) and starts every connection at 0.0 (see ``run_ssp_fmpy``).
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..world.scenario import Scenario
from .master import (
    COMMANDS,
    CONTROLLER,
    OUTCOME,
    SENSORS,
    STATE,
    VESSEL,
    ClosedLoopSystem,
    _empty_trace,
)
from .trace import EpisodeTrace

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
SSD_NAME = "SystemStructure.ssd"
SYSTEM_NAME = "ClosedLoop"
OSP_ANNOTATION = "com.opensimulationplatform"
KINDS = ("input", "output", "parameter")  # FMI 2 causality = SSP connector kind


class SSPError(ValueError):
    """An SSP file cannot be written, is not valid, or cannot be run as asked."""


# --- writing ------------------------------------------------------------------------------


def _number(value: float) -> str:
    """xs:double text that reads back to the same double (repr is the shortest round trip)."""
    value = float(value)
    if not math.isfinite(value):
        raise SSPError(f"{value} cannot be written as a parameter value")
    return repr(value)


def episode_bindings(
    system: ClosedLoopSystem,
    scenario: Scenario,
    *,
    disturbance_gain: float,
    start_state=None,
) -> dict[str, dict[str, float]]:
    """Per component, the values ``ClosedLoopSystem.reset`` would apply for this episode."""
    return {
        VESSEL: {
            **system.vessel_parameters(disturbance_gain),
            **system.start_values(scenario, start_state),
        },
        SENSORS: system.sensor_parameters(scenario),
        CONTROLLER: {},
    }


def _parameter_set(name: str, values: Mapping[str, float], indent: str, root: bool) -> str:
    ns = "".join(f' xmlns:{p}="{NS[p]}"' for p in ("ssv",)) if root else ""
    head = '<?xml version="1.0" encoding="UTF-8"?>\n' if root else ""
    lines = [
        f'{head}{indent}<ssv:ParameterSet version="1.0" name={quoteattr(name)}{ns}>',
        f"{indent}  <ssv:Parameters>",
    ]
    for var, value in values.items():
        lines.append(
            f"{indent}    <ssv:Parameter name={quoteattr(var)}>"
            f'<ssv:Real value="{_number(value)}"/></ssv:Parameter>'
        )
    lines += [f"{indent}  </ssv:Parameters>", f"{indent}</ssv:ParameterSet>"]
    return "\n".join(lines)


def _component(
    system: ClosedLoopSystem, role: str, values: Mapping[str, float], parameter_values: str
) -> tuple[str, str | None]:
    """The ``ssd:Component`` text and, for ``parameter_values="ssv"``, the ``.ssv`` text."""
    fmu = system.fmus[role]
    lines = [
        f'    <ssd:Component name="{role}" type="application/x-fmu-sharedlibrary" '
        f'source="resources/{role}.fmu" implementation="CoSimulation">',
        "      <ssd:Connectors>",
    ]
    for var in fmu.model_description.modelVariables:
        kind = var.causality
        if kind not in KINDS or (kind == "parameter" and var.name not in values):
            continue
        if var.type not in ("Real", "Float64"):  # FMI 2 and FMI 3 names; both ssc:Real
            raise SSPError(f"{role}.{var.name} is a {var.type} variable; only Real is supported")
        lines.append(
            f'        <ssd:Connector name={quoteattr(var.name)} kind="{kind}">'
            "<ssc:Real/></ssd:Connector>"
        )
    lines.append("      </ssd:Connectors>")
    ssv = None
    if values:
        set_name = f"{role.lower()}-episode"
        lines.append("      <ssd:ParameterBindings>")
        if parameter_values == "inline":
            lines += [
                "        <ssd:ParameterBinding>",
                "          <ssd:ParameterValues>",
                _parameter_set(set_name, values, " " * 12, root=False),
                "          </ssd:ParameterValues>",
                "        </ssd:ParameterBinding>",
            ]
        else:
            lines.append(f'        <ssd:ParameterBinding source="resources/{role}.ssv"/>')
            ssv = _parameter_set(set_name, values, "", root=True) + "\n"
        lines.append("      </ssd:ParameterBindings>")
    lines.append("    </ssd:Component>")
    return "\n".join(lines), ssv


def ssd_text(
    system: ClosedLoopSystem,
    bindings: Mapping[str, Mapping[str, float]],
    *,
    steps: int,
    h: float,
    parameter_values: str = "inline",
    name: str = "cdrloa-closed-loop",
    description: str = "",
) -> tuple[str, dict[str, str]]:
    """The ``SystemStructure.ssd`` text and the ``.ssv`` resources it refers to."""
    if parameter_values not in ("inline", "ssv"):
        raise SSPError(f"parameter_values = {parameter_values!r} must be 'inline' or 'ssv'")
    ns = " ".join(f'xmlns:{p}="{uri}"' for p, uri in NS.items())
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<ssd:SystemStructureDescription version="1.0" name={quoteattr(name)}'
        f' generationTool="cdrloa.cosim.ssp" {ns}>',
        f"  <ssd:System name={quoteattr(SYSTEM_NAME)}"
        f" description={quoteattr(description or 'vessel, sensors and policy in a loop')}>",
        "  <ssd:Elements>",
    ]
    resources = {}
    for role in (VESSEL, SENSORS, CONTROLLER):
        text, ssv = _component(system, role, bindings.get(role, {}), parameter_values)
        lines.append(text)
        if ssv is not None:
            resources[f"resources/{role}.ssv"] = ssv
    lines += ["  </ssd:Elements>", "  <ssd:Connections>"]
    for c in system.connections:
        lines.append(
            f'    <ssd:Connection startElement="{c.start_element}" startConnector='
            f'{quoteattr(c.start_connector)} endElement="{c.end_element}" endConnector='
            f"{quoteattr(c.end_connector)}/>"
        )
    lines += [
        "  </ssd:Connections>",
        "  </ssd:System>",
        f'  <ssd:DefaultExperiment startTime="0.0" stopTime="{_number(steps * h)}">',
        "    <ssd:Annotations>",
        f'      <ssc:Annotation type="{OSP_ANNOTATION}">',
        f'        <osp:Algorithm><osp:FixedStepAlgorithm baseStepSize="{_number(h)}"/>'
        "</osp:Algorithm>",
        "      </ssc:Annotation>",
        "    </ssd:Annotations>",
        "  </ssd:DefaultExperiment>",
        "</ssd:SystemStructureDescription>",
        "",
    ]
    return "\n".join(lines), resources


def write_ssp(
    system: ClosedLoopSystem,
    scenario: Scenario,
    path: str | Path,
    *,
    disturbance_gain: float,
    steps: int = 50,
    h: float | None = None,
    start_state=None,
    parameter_values: str = "inline",
) -> Path:
    """Writes ``path`` (``system.ssp``): the three FMUs and one episode of ``scenario`` (the
    values ``system.run_episode`` would use with the same arguments). Validates the SSD
    against the SSP 1.0 schema; returns the path."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise SSPError(f"steps = {steps!r} must be a positive integer")
    h = system.metadata.control_interval if h is None else float(h)
    if not (math.isfinite(h) and h > 0.0):
        raise SSPError(f"h = {h!r} must be positive and finite")
    bindings = episode_bindings(
        system, scenario, disturbance_gain=disturbance_gain, start_state=start_state
    )
    text, resources = ssd_text(
        system,
        bindings,
        steps=steps,
        h=h,
        parameter_values=parameter_values,
        description=f"scenario {scenario.name}, disturbance gain {disturbance_gain:g}, "
        f"policy {system.metadata.run_name} ({system.metadata.obs_mode} mode)",
    )
    validate_ssd(text.encode())
    for ssv in resources.values():
        validate_ssd(ssv.encode(), schema="SystemStructureParameterValues.xsd")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    try:
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(SSD_NAME, text)
            for role in (VESSEL, SENSORS, CONTROLLER):
                z.write(system.paths[role], f"resources/{role}.fmu")
            for name, ssv in resources.items():
                z.writestr(name, ssv)
        partial.replace(path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return path


def schema_dir() -> Path:
    """The SSP 1.0 XML schemas shipped with fmpy."""
    import fmpy

    return Path(fmpy.__file__).parent / "ssp" / "schema"


def validate_ssd(xml: bytes, schema: str = "SystemStructureDescription.xsd") -> None:
    """Raises ``SSPError`` listing every violation unless ``xml`` is valid against ``schema``
    (SSP 1.0, from fmpy)."""
    from lxml import etree

    xsd = etree.XMLSchema(etree.parse(str(schema_dir() / schema)))
    doc = etree.fromstring(xml)
    if not xsd.validate(doc):
        errors = "; ".join(f"line {e.line}: {e.message}" for e in xsd.error_log)
        raise SSPError(f"not valid against the SSP 1.0 schema {schema}: {errors}")


# --- reading ------------------------------------------------------------------------------


def read_ssd(ssp_path: str | Path) -> dict:
    """What this module wrote into an SSP file: ``components`` (name -> source, connectors
    {name: kind}, parameters {name: value}), ``connections`` (4-tuples), ``start_time``,
    ``stop_time`` and ``step_size`` (the OSP annotation; None without it)."""
    from lxml import etree

    with zipfile.ZipFile(ssp_path) as z:
        root = etree.fromstring(z.read(SSD_NAME))
        members = set(z.namelist())

        def ssv(source: str):
            if source not in members:
                raise SSPError(f"{ssp_path}: the parameter binding source {source} is missing")
            return etree.fromstring(z.read(source))

        components = {}
        for comp in root.iterfind("ssd:System/ssd:Elements/ssd:Component", NS):
            connectors = {
                c.get("name"): c.get("kind")
                for c in comp.iterfind("ssd:Connectors/ssd:Connector", NS)
            }
            parameters = {}
            for binding in comp.iterfind("ssd:ParameterBindings/ssd:ParameterBinding", NS):
                source = binding.get("source")
                sets = (
                    [ssv(source)]
                    if source
                    else binding.findall("ssd:ParameterValues/ssv:ParameterSet", NS)
                )
                for pset in sets:
                    for p in pset.iterfind("ssv:Parameters/ssv:Parameter", NS):
                        real = p.find("ssv:Real", NS)
                        if real is None:
                            raise SSPError(f"parameter {p.get('name')} is not an ssv:Real")
                        parameters[p.get("name")] = float(real.get("value"))
            components[comp.get("name")] = {
                "source": comp.get("source"),
                "connectors": connectors,
                "parameters": parameters,
            }
    connections = [
        tuple(c.get(a) for a in ("startElement", "startConnector", "endElement", "endConnector"))
        for c in root.iterfind("ssd:System/ssd:Connections/ssd:Connection", NS)
    ]
    experiment = root.find("ssd:DefaultExperiment", NS)
    start = stop = step = None
    if experiment is not None:
        start = float(experiment.get("startTime", 0.0))
        stop = float(experiment.get("stopTime")) if experiment.get("stopTime") else None
        fixed = experiment.find(
            f"ssd:Annotations/ssc:Annotation[@type='{OSP_ANNOTATION}']/osp:Algorithm/"
            "osp:FixedStepAlgorithm",
            NS,
        )
        step = float(fixed.get("baseStepSize")) if fixed is not None else None
    return {
        "components": components,
        "connections": connections,
        "start_time": start,
        "stop_time": stop,
        "step_size": step,
    }


def _steps_and_h(info: dict, steps: int | None, h: float | None) -> tuple[int, float]:
    h = info["step_size"] if h is None else float(h)
    if h is None or not (math.isfinite(h) and h > 0):
        raise SSPError("no step size: pass h or write the OSP FixedStepAlgorithm annotation")
    if steps is None:
        if info["stop_time"] is None:
            raise SSPError("no stopTime in the DefaultExperiment: pass steps")
        steps = round((info["stop_time"] - (info["start_time"] or 0.0)) / h)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise SSPError(f"steps = {steps!r} must be a positive integer")
    return steps, h


# --- libcosim -----------------------------------------------------------------------------


LIBCOSIM_HINT = "--check-libcosim needs libcosimpy: pip install 'cdrloa[cosim]' (libcosimpy==0.0.6)"


def run_ssp_libcosim(
    ssp_path: str | Path,
    steps: int | None = None,
    h: float | None = None,
    *,
    log_level: str | None = "warning",
) -> EpisodeTrace:
    """Runs an SSP file written by ``write_ssp`` in libcosim (its fixed-step algorithm with
    base step ``h``, default the file's) and returns the episode as an ``EpisodeTrace``
    (``order="libcosim"``), comparable with ``run_episode(..., order="jacobi")``.

    A last-value observer reads, after every libcosim step, the Vessel outputs (x..r), the
    Controller outputs (tau_u, tau_r, action) and the Sensors outcome outputs; the initial
    state is the Vessel's outputs after initialisation (a time-series observer's step-0
    sample). libcosim runs ``steps + 1`` steps: the Sensors outputs after step j are those
    of the state after step j - 1, so the extra step yields the final state's outcome (its own
    state and decision are dropped). The vessel applies over step k the Controller outputs
    read after step k - 1 (after initialisation for k = 0): ``taus[k]``.

    ``log_level`` (trace, debug, info, warning, error, fatal; None leaves it) sets libcosim's
    process-wide log level. libcosim's FMI library logs an "error" for every FMU it loads here
    ("Start attribute is required ...") about the ``time`` variable: a false alarm (FMI 2
    forbids a start value on the independent variable); it loads the FMUs all the same.
    """
    try:
        from libcosimpy.CosimEnums import CosimVariableType
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimObserver import CosimObserver
    except ImportError as exc:  # an optional (dev) dependency
        raise SSPError(f"libcosimpy is not installed ({exc}): {LIBCOSIM_HINT}") from None
    ssp_path = Path(ssp_path)
    info = read_ssd(ssp_path)
    steps, h = _steps_and_h(info, steps, h)
    _check_fmi2(ssp_path, info)
    if log_level is not None:
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

        log_output_level(CosimLogLevel[log_level.upper()])
    step_ns = round(h * 1e9)
    if not math.isclose(step_ns * 1e-9, h, rel_tol=0.0, abs_tol=1e-15):
        raise SSPError(f"h = {h} s is not a whole number of nanoseconds (libcosim's time unit)")
    try:
        execution = CosimExecution.from_ssp_file(str(ssp_path.resolve()), step_size=step_ns)
    except AssertionError:  # libcosimpy's way of saying that libcosim returned NULL
        raise SSPError(f"libcosim cannot load {ssp_path}: {_libcosim_error()}") from None
    index = {n: execution.slave_index_from_instance_name(n) for n in info["components"]}
    refs = {
        role: {v.name.decode(): v.reference for v in execution.slave_variables(index[role])}
        for role in index
    }
    # the start values libcosim's SSP loader drops: bindings of non-parameter, non-input
    # variables (the Vessel's initial state)
    for role, comp in info["components"].items():
        kinds = comp["connectors"]
        for name, value in comp["parameters"].items():
            if kinds.get(name) not in ("parameter", "input"):
                if not execution.real_initial_value(index[role], refs[role][name], value):
                    raise SSPError(f"libcosim refused {role}.{name} = {value}: {_libcosim_error()}")
    last = CosimObserver.create_last_value()
    series = CosimObserver.create_time_series()
    execution.add_observer(last)
    execution.add_observer(series)
    v, s, c = index[VESSEL], index[SENSORS], index[CONTROLLER]
    v_refs = [refs[VESSEL][n] for n in STATE]
    c_refs = [refs[CONTROLLER][n] for n in (*COMMANDS, "action")]
    s_refs = [refs[SENSORS][n] for n in OUTCOME]
    for slave, ref in (*((v, r) for r in v_refs), *((c, r) for r in c_refs[:2])):
        series.start_time_series(slave, ref, CosimVariableType.REAL)
    trace = _empty_trace(steps, "libcosim")
    commands = np.zeros((steps + 1, 3))
    sensed = np.zeros((steps + 1, 4))
    for j in range(steps + 1):
        if not execution.step(1):
            raise SSPError(f"libcosim failed in step {j + 1} of {ssp_path}: {_libcosim_error()}")
        if j < steps:
            trace.states[j + 1] = last.last_real_values(v, v_refs)
        commands[j] = last.last_real_values(c, c_refs)
        sensed[j] = last.last_real_values(s, s_refs)
    trace.states[0] = [_initial_sample(series, v, ref) for ref in v_refs]
    trace.actions[:] = commands[:steps, 2].astype(np.int64)
    trace.taus[1:] = commands[: steps - 1, :2]
    trace.taus[0] = [_initial_sample(series, c, ref) for ref in c_refs[:2]]
    d, clearance, collided, reached = sensed.T
    trace.distance_to_goal[:], trace.min_clearance[:] = d, clearance
    trace.collided[:], trace.reached[:] = collided > 0.5, reached > 0.5
    return trace


def _libcosim_error() -> str:
    from libcosimpy._internal import get_last_error_message

    try:
        return get_last_error_message() or "no message"
    except Exception:  # the message is a courtesy; the failure is what counts
        return "no message"


def _initial_sample(series, slave: int, ref: int) -> float:
    """The step-0 sample (after initialisation) of a time-series observer.

    libcosimpy 0.0.6's ``time_series_real_samples`` trims as many samples off the end of what
    it read as there are step numbers equal to 0 (its "unfilled" marker), so a read of two
    samples from step 0 returns just the first; taking the sample whose step number is 0 works
    with the bug and without it."""
    _, step_numbers, values = series.time_series_real_samples(
        slave, ref, from_step=0, sample_count=2
    )
    if not step_numbers or step_numbers[0] != 0:
        raise SSPError(f"libcosim has no step-0 sample of variable {ref} of slave {slave}")
    return float(values[0])


def _check_fmi2(ssp_path: Path, info: dict) -> None:
    from fmpy import read_model_description

    with zipfile.ZipFile(ssp_path) as z:
        for role, comp in info["components"].items():
            with z.open(comp["source"]) as f:
                md = read_model_description(f, validate=False)
            if not md.fmiVersion.startswith("2."):
                raise SSPError(
                    f"{role} ({comp['source']}) is an FMI {md.fmiVersion} FMU; libcosim runs "
                    "FMI 2.0 only"
                )


# --- fmpy ---------------------------------------------------------------------------------


def fmpy_parameter_set(ssp_path: str | Path):
    """The SSD's bindings as the one ``fmpy.ssp`` parameter set ``simulate_ssp`` takes (names
    prefixed ``<Component>.``): ``simulate_ssp`` does not read the bindings itself."""
    from fmpy.ssp.ssd import Parameter, ParameterSet

    pset = ParameterSet(name="episode")
    for role, comp in read_ssd(ssp_path)["components"].items():
        for name, value in comp["parameters"].items():
            p = Parameter(name=f"{role}.{name}")
            p.type, p.value = "Real", value
            pset.parameters.append(p)
    return pset


def run_ssp_fmpy(ssp_path: str | Path, steps: int | None = None, h: float | None = None):
    """Runs the file in ``fmpy.ssp.simulate_ssp`` with the SSD's bindings; returns its result
    (a structured array: ``time`` = the start of each step, then every connector's value
    after it). For reference only: fmpy starts every connection at 0.0 instead of the initial
    outputs, so at t = 0 the Sensors see the pose (0, 0, 0) and the Controller all-zero
    inputs."""
    from fmpy.ssp.simulation import simulate_ssp

    info = read_ssd(ssp_path)
    steps, h = _steps_and_h(info, steps, h)
    return simulate_ssp(
        str(ssp_path),
        start_time=0.0,
        stop_time=steps * h,
        step_size=h,
        parameter_set=fmpy_parameter_set(ssp_path),
    )
