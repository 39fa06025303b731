"""pytest plugin: FMU-in-the-loop checks of an exported policy in your own test suite.

Installed with the package (entry point ``pytest11: cdrloa``), so it loads in every pytest run
of the environment. It therefore imports nothing heavy itself (fmpy, onnxruntime, numpy and
``cdrloa.validate`` load inside the fixtures, when a closed-loop check runs) and stays silent
unless it is configured or used (importing the ``cdrloa`` package first is light too: it
imports neither gymnasium nor numpy).

Configuration (command line wins over the ini file)::

    --cdrloa-policy PATH   policy.onnx (onnxruntime in the loop) or a Controller.fmu
                           (co-simulation), told apart by the suffix; ini: cdrloa_policy
    --cdrloa-fmu PATH      the vessel FMU; default: the library's own Vessel.fmu, built on
                           first use; ini: cdrloa_fmu

Relative command-line paths resolve against the invocation directory, relative ini paths
against the rootdir. A command-line path that does not exist is a usage error; an ini path that
does not exist fails the tests that use it (so unrelated tests still run before it is built).

Fixtures (session scope): ``cdrloa_fmu`` (Path), ``cdrloa_policy`` (Path; skips the test when
no policy is configured) and ``cdrloa_closed_loop`` (a :class:`ClosedLoop`: call it to run
``cdrloa.validate.validate`` for the configured policy and FMU). Function scope:
``cdrloa_outcome``, the outcome of the test's ``cdrloa_closed_loop`` marker.

Marker::

    @pytest.mark.cdrloa_closed_loop("random:200", min_success=0.95, max_collision=0.0)
    def test_policy(): ...

The plugin adds the ``cdrloa_outcome`` fixture to every test carrying the marker, so the run
happens at setup through the same (overridable) fixtures; the thresholds are checked in
``pytest_runtest_call`` before the test body, and a miss fails the test with the rates, their
95 % intervals and the worst scenarios by name.

Helpers for assertions in a test body: :func:`assert_success` and :func:`format_outcome`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from ..util.shadowing import check_not_shadowed

check_not_shadowed()  # a clear error, not a plugin failing on an empty cdrloa

if TYPE_CHECKING:  # annotations only: importing these here would load numpy and fmpy
    from ..validate.command import ValidationOutcome
    from ..validate.runner import RunResult

MARKER = "cdrloa_closed_loop"
# marker keyword -> what it becomes in the run (validate() keywords are passed through)
_MARKER_RUN_KEYS = ("scenarios", "disturbance", "families", "order", "steps", "seed", "batch_size")
_MARKER_KEYS = (*_MARKER_RUN_KEYS, "min_success", "max_collision")
_BOUND = ("policy", "controller_fmu", "run", "fmu")
_NO_POLICY = (
    "no cdrloa policy configured: pass --cdrloa-policy PATH (a policy.onnx or a Controller.fmu) "
    "or set cdrloa_policy in the ini file"
)


# ---------------------------------------------------------------------------------------------
# configuration


class _Setting:
    """One configured path and where it came from (for messages)."""

    def __init__(self, path: Path | None, source: str) -> None:
        self.path = path
        self.source = source  # "--cdrloa-policy" | "ini cdrloa_policy" | ""

    def __bool__(self) -> bool:
        return self.path is not None

    def describe(self) -> str:
        return f"{self.path} ({self.source})"


class _State:
    """Per-session settings and the cache of closed-loop runs."""

    def __init__(self, policy: _Setting, fmu: _Setting) -> None:
        self.policy = policy
        self.fmu = fmu
        self.runs: dict = {}  # cache key -> ValidationOutcome


_STATE = pytest.StashKey[_State]()
_OUTCOME = pytest.StashKey["ValidationOutcome"]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("cdrloa", "cdrloa closed-loop checks (policy against the vessel FMU)")
    group.addoption(
        "--cdrloa-policy",
        metavar="PATH",
        default=None,
        help="policy.onnx or Controller.fmu flown by the cdrloa fixtures and marker "
        "(ini: cdrloa_policy)",
    )
    group.addoption(
        "--cdrloa-fmu",
        metavar="PATH",
        default=None,
        help="vessel FMU for the cdrloa fixtures and marker (default: the library's own "
        "Vessel.fmu, built on first use; ini: cdrloa_fmu)",
    )
    parser.addini(
        "cdrloa_policy",
        "policy.onnx or Controller.fmu for cdrloa closed-loop checks (relative to the rootdir)",
        type="string",
        default="",
    )
    parser.addini(
        "cdrloa_fmu",
        "vessel FMU for cdrloa closed-loop checks (relative to the rootdir; default: the "
        "library's own Vessel.fmu)",
        type="string",
        default="",
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        f"{MARKER}(scenarios='random:200', *, min_success=None, max_collision=None, "
        "disturbance='off', families=(), seed=0, steps=50): fly the configured cdrloa policy "
        "against the vessel FMU over the scenarios and fail the test when the success rate is "
        "below min_success or the collision rate above max_collision (cdrloa.testing)",
    )
    policy = _setting(config, "policy")
    fmu = _setting(config, "fmu")
    for setting in (policy, fmu):
        if setting.source.startswith("--"):  # explicit on the command line: check now
            problem = _path_problem(setting, policy=setting is policy)
            if problem:
                raise pytest.UsageError(problem)
    config.stash[_STATE] = _State(policy, fmu)


def _setting(config: pytest.Config, name: str) -> _Setting:
    value = config.getoption(f"cdrloa_{name}")
    if value:
        return _Setting(_absolute(config.invocation_params.dir, value), f"--cdrloa-{name}")
    value = str(config.getini(f"cdrloa_{name}") or "").strip()
    if value:
        return _Setting(_absolute(config.rootpath, value), f"ini cdrloa_{name}")
    return _Setting(None, "")


def _absolute(base: Path, value: str) -> Path:
    path = Path(value).expanduser()
    return path if path.is_absolute() else Path(base) / path


def _path_problem(setting: _Setting, *, policy: bool) -> str | None:
    path = setting.path
    if path is None:
        return None
    what = "policy" if policy else "vessel FMU"
    if path.is_dir():
        hint = "the policy.onnx or Controller.fmu in it" if policy else "the .fmu file"
        return f"{setting.source} {path}: is a directory; give {hint}"
    if not path.is_file():
        return f"{setting.source} {path}: no such {what} file"
    if policy and path.suffix.lower() not in (".onnx", ".fmu"):
        return f"{setting.source} {path}: not a policy: expected a .onnx or a Controller .fmu"
    return None


def _state(config: pytest.Config) -> _State:
    return config.stash[_STATE]


def pytest_report_header(config: pytest.Config) -> list[str] | None:
    state = config.stash.get(_STATE, None)
    if state is None or not (state.policy or state.fmu):
        return None  # not configured: say nothing
    policy = state.policy.describe() if state.policy else "none (closed-loop tests skip)"
    fmu = state.fmu.describe() if state.fmu else "the library's own Vessel.fmu"
    return [f"cdrloa: policy {policy}; vessel FMU {fmu}"]


# ---------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="session")
def cdrloa_fmu(pytestconfig: pytest.Config) -> Path:
    """The vessel FMU: ``--cdrloa-fmu`` / ini ``cdrloa_fmu``, else the library's own build."""
    setting = _state(pytestconfig).fmu
    if setting:
        problem = _path_problem(setting, policy=False)
        if problem:
            pytest.fail(problem, pytrace=False)
        return setting.path
    from ..fmi.builder import BuildError, ensure_fmu

    try:
        return ensure_fmu()
    except BuildError as exc:
        pytest.fail(f"cdrloa: could not build the library's Vessel.fmu: {exc}", pytrace=False)


@pytest.fixture(scope="session")
def cdrloa_policy(pytestconfig: pytest.Config) -> Path:
    """The policy under test (``--cdrloa-policy`` / ini ``cdrloa_policy``): a ``.onnx`` file or
    a Controller ``.fmu``. Skips the test when none is configured. Override it (at session
    scope) to supply a policy from a fixture, e.g. one exported in the test session."""
    setting = _state(pytestconfig).policy
    if not setting:
        pytest.skip(_NO_POLICY)
    problem = _path_problem(setting, policy=True)
    if problem:
        pytest.fail(problem, pytrace=False)
    return setting.path


@pytest.fixture(scope="session")
def cdrloa_closed_loop(
    pytestconfig: pytest.Config, cdrloa_policy: Path, cdrloa_fmu: Path
) -> ClosedLoop:
    """``run(scenarios="random:200", disturbance="off", families=(), **kwargs)`` ->
    ``ValidationOutcome`` for the configured policy and FMU (see :class:`ClosedLoop`)."""
    return ClosedLoop(Path(cdrloa_policy), Path(cdrloa_fmu), _state(pytestconfig).runs)


@pytest.fixture
def cdrloa_outcome(request: pytest.FixtureRequest) -> ValidationOutcome:
    """The outcome of this test's ``@pytest.mark.cdrloa_closed_loop`` run."""
    if request.node.get_closest_marker(MARKER) is None:
        pytest.fail(
            f"the cdrloa_outcome fixture needs a @pytest.mark.{MARKER}(...) on the test; "
            "without one, call the cdrloa_closed_loop fixture",
            pytrace=False,
        )
    return request.getfixturevalue("_cdrloa_marker_run")


@pytest.fixture
def _cdrloa_marker_run(request: pytest.FixtureRequest):
    """Added to every test carrying the marker: runs the marker's closed loop at setup."""
    marker = request.node.get_closest_marker(MARKER)
    if marker is None:  # a sibling parametrisation without the marker
        return None
    kwargs = _marker_kwargs(marker)
    run = request.getfixturevalue("cdrloa_closed_loop")  # skips when no policy is configured
    outcome = run(**kwargs)
    request.node.stash[_OUTCOME] = outcome
    return outcome


def _marker_kwargs(marker: pytest.Mark) -> dict:
    def bad(why: str):
        pytest.fail(f"@pytest.mark.{MARKER}: {why}", pytrace=False)

    if len(marker.args) > 1:
        bad(f"takes at most one positional argument (scenarios), got {len(marker.args)}")
    kwargs = dict(marker.kwargs)
    if marker.args:
        if "scenarios" in kwargs:
            bad("scenarios given both positionally and by keyword")
        kwargs["scenarios"] = marker.args[0]
    unknown = sorted(set(kwargs) - set(_MARKER_KEYS))
    if unknown:
        bad(f"unknown arguments {unknown}; known: {', '.join(_MARKER_KEYS)}")
    for name in ("min_success", "max_collision"):
        try:
            _check_rate(name, kwargs.get(name))
        except ValueError as exc:
            bad(str(exc))
    return kwargs


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker(MARKER) is None:
            continue
        names = getattr(item, "fixturenames", None)  # Function items only
        if names is not None and "_cdrloa_marker_run" not in names:
            names.append("_cdrloa_marker_run")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_call(item: pytest.Item) -> None:
    """The marker's verdict, before the test body runs."""
    marker = item.get_closest_marker(MARKER)
    if marker is None:
        return
    outcome = item.stash.get(_OUTCOME, None)
    if outcome is None:
        return  # not a Function item, or the run did not happen (setup reported why)
    thresholds = (marker.kwargs.get("min_success"), marker.kwargs.get("max_collision"))
    problems = _verdict(outcome, 0, *thresholds)
    if problems:
        pytest.fail(_failure_message(outcome, 0, problems, worst=5), pytrace=False)


# ---------------------------------------------------------------------------------------------
# the closed loop


class ClosedLoop:
    """The ``cdrloa_closed_loop`` fixture: ``cdrloa.validate.validate`` bound to one policy and
    one vessel FMU.

    ``run(scenarios="random:200", disturbance="off", families=(), *, min_success=None,
    max_collision=None, **kwargs)`` returns a ``ValidationOutcome``: ``.passed`` (the given
    thresholds on the nominal run), ``.info`` and ``.results`` (the nominal run first, then one
    per robustness family; ``results[0].summary["success"]["rate"]``, ``["ci95"]``,
    ``results[0].episodes``). ``scenarios``: ``paper``, ``random:N[:SEED]``,
    ``certified:N[:SEED]``, a scenario file or a directory of them, each optionally after
    ``mirrored:``. ``families``: a sequence, a
    comma list or ``"all"``. Other keywords (``seed``, ``steps``, ``order``, ``batch_size``,
    ``report``, ``figures``, ``progress``) go to
    ``validate``.

    Runs are cached for the session (one run serves every test asking for the same scenarios
    and conditions; thresholds do not count), except with ``report=`` or ``cache=False``. Treat
    outcomes as read-only.
    """

    def __init__(self, policy: Path, fmu: Path, cache: dict | None = None) -> None:
        self.policy = policy
        self.fmu = fmu
        self.kind = "controller-fmu" if policy.suffix.lower() == ".fmu" else "onnx"
        self._cache = {} if cache is None else cache

    def __repr__(self) -> str:
        return f"ClosedLoop(policy={str(self.policy)!r}, fmu={str(self.fmu)!r})"

    def __call__(
        self,
        scenarios: str = "random:200",
        disturbance: str | float = "off",
        families: Any = (),
        *,
        min_success: float | None = None,
        max_collision: float | None = None,
        cache: bool = True,
        **kwargs: Any,
    ) -> ValidationOutcome:
        __tracebackhide__ = True
        bound = sorted(set(kwargs) & set(_BOUND))
        if bound:
            raise TypeError(
                f"cdrloa_closed_loop is bound to {self.policy} and {self.fmu}; it takes no "
                f"{bound} (configure --cdrloa-policy / --cdrloa-fmu or override the fixtures)"
            )
        if "thresholds" in kwargs:
            raise TypeError("give min_success= / max_collision= instead of thresholds=")
        from ..validate.runner import FAMILIES, Thresholds

        if isinstance(families, str):
            families = FAMILIES if families == "all" else [f for f in families.split(",") if f]
        families = tuple(families)
        for name, value in (("min_success", min_success), ("max_collision", max_collision)):
            _check_rate(name, value)
        key = (str(scenarios), str(disturbance), families, tuple(sorted(kwargs.items())))
        cacheable = cache and kwargs.get("report") is None
        try:
            hash(key)
        except TypeError:
            cacheable = False
        outcome = self._cache.get(key) if cacheable else None
        if outcome is None:
            outcome = self._validate(str(scenarios), disturbance, families, kwargs)
            if cacheable:
                self._cache[key] = outcome
        return _with_thresholds(outcome, Thresholds(min_success, max_collision))

    def _validate(self, scenarios, disturbance, families, kwargs) -> ValidationOutcome:
        __tracebackhide__ = True
        from ..validate.command import validate

        where = {"controller_fmu" if self.kind == "controller-fmu" else "policy": self.policy}
        try:
            return validate(
                **where,
                fmu=self.fmu,
                scenarios=scenarios,
                disturbance=disturbance,
                families=families,
                **kwargs,
            )
        except _input_errors() as exc:  # the message names the file or option
            pytest.fail(f"cdrloa closed loop ({self.kind} {self.policy}): {exc}", pytrace=False)


def _with_thresholds(outcome: ValidationOutcome, thresholds) -> ValidationOutcome:
    from dataclasses import replace

    info = replace(
        outcome.info,
        thresholds=thresholds,
        failures=thresholds.failures(outcome.results[0].summary),
    )
    return replace(outcome, info=info)


def _input_errors() -> tuple[type[BaseException], ...]:
    """Errors meaning the input is unusable (a file, a scenario spec, a metadata mismatch)."""
    from ..fmi.builder import BuildError
    from ..fmi.fmu import FMUFileError
    from ..policy.metadata import PolicyMetadataError
    from ..policy.onnx_policy import PolicyFileError, PolicyInputError
    from ..validate.command import ValidationInputError
    from ..world.scenario import ScenarioError

    return (
        BuildError,
        FMUFileError,
        PolicyFileError,
        PolicyInputError,
        PolicyMetadataError,
        ScenarioError,
        ValidationInputError,
    )


# ---------------------------------------------------------------------------------------------
# assertions


def assert_success(
    outcome: ValidationOutcome,
    at_least: float | None = 1.0,
    *,
    no_collision: bool = False,
    max_collision: float | None = None,
    run: int | str = 0,
    worst: int = 5,
) -> None:
    """Assert that a closed-loop run reached the goal often enough and collided rarely enough.

    ``at_least``: the minimum success rate (point estimate, 0..1; ``None``: not checked).
    ``no_collision``: no episode may collide (the same as ``max_collision=0``).
    ``max_collision``: the maximum collision rate. ``run``: which run of the outcome to judge,
    an index into ``outcome.results`` (0, the nominal run) or a family / label name.
    On failure raises ``AssertionError`` whose message gives the rates with their Wilson 95 %
    intervals, the thresholds missed and the ``worst`` unsuccessful scenarios by name.
    """
    __tracebackhide__ = True
    if no_collision:
        if max_collision not in (None, 0, 0.0):
            raise ValueError("no_collision=True contradicts max_collision > 0")
        max_collision = 0.0
    problems = _verdict(outcome, run, at_least, max_collision)
    if problems:
        raise AssertionError(_failure_message(outcome, run, problems, worst))


def format_outcome(outcome: ValidationOutcome, run: int | str = 0, worst: int = 5) -> str:
    """A readable summary of one run: controller, plant, rates with 95 % intervals and the worst
    unsuccessful scenarios (for messages and logs)."""
    result = _select(outcome, run)
    s = result.summary
    name = result.family if result.label == result.family else f"{result.family} / {result.label}"
    lines = [
        f"{outcome.info.controller} against {outcome.info.plant_fmu} ({outcome.info.coupling})",
        f"run: {name} (scenarios {outcome.info.scenarios}; "
        f"{result.conditions.describe()}), {s['episodes']} episodes",
    ]
    for name in ("success", "collision", "timeout"):
        rate = s[name]
        lo, hi = rate["ci95"]
        lines.append(
            f"  {name:<9} {rate['rate']:.3f} ({rate['count']}/{rate['n']}), "
            f"95 % CI [{lo:.3f}, {hi:.3f}]"
        )
    bad = _worst(result)
    if bad and worst > 0:
        lines.append(f"worst scenarios ({min(worst, len(bad))} of {len(bad)} unsuccessful):")
        width = max(len(e.scenario) for e in bad[:worst])
        for e in bad[:worst]:
            what = "collision" if e.collision else "timeout  "
            lines.append(
                f"  {e.scenario:<{width}}  {what}  min clearance {e.min_clearance:.2f} m, "
                f"final distance to goal {e.final_distance:.2f} m"
            )
    elif not bad:
        lines.append("every episode reached the goal without a collision")
    return "\n".join(lines)


def _check_rate(name: str, value) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}={value!r} must be a number in [0, 1]")
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name}={value!r} must be in [0, 1]")


def _select(outcome: ValidationOutcome, run: int | str) -> RunResult:
    results = outcome.results
    if isinstance(run, int):
        if not -len(results) <= run < len(results):
            raise ValueError(f"run={run}: the outcome has {len(results)} runs")
        return results[run]
    for r in results:
        if run in (r.family, r.label):
            return r
    names = ", ".join(f"{r.family!r}/{r.label!r}" for r in results)
    raise ValueError(f"run={run!r}: no such family or label; the outcome has {names}")


def _verdict(outcome, run, min_success, max_collision) -> list[str]:
    _check_rate("min_success", min_success)
    _check_rate("max_collision", max_collision)
    s = _select(outcome, run).summary
    problems = []
    success, collision = s["success"], s["collision"]
    if min_success is not None and success["rate"] < min_success:
        problems.append(
            f"success rate {success['rate']:.3f} ({success['count']}/{success['n']})"
            f" is below the required {min_success:g}"
        )
    if max_collision is not None and collision["rate"] > max_collision:
        allowed = "none allowed" if max_collision == 0 else f"at most {max_collision:g} allowed"
        problems.append(
            f"collision rate {collision['rate']:.3f} ({collision['count']}/"
            f"{collision['n']}), {allowed}"
        )
    return problems


def _failure_message(outcome, run, problems: list[str], worst: int) -> str:
    head = "closed-loop check failed: " + "; ".join(problems)
    return head + "\n" + format_outcome(outcome, run, worst)


def _worst(result: RunResult) -> list:
    """Unsuccessful episodes, worst first: collisions by depth, then timeouts by distance."""
    bad = [e for e in result.episodes if not e.success]

    def badness(e):
        if e.collision:
            return (0, e.min_clearance, e.scenario)
        return (1, -e.final_distance if math.isfinite(e.final_distance) else 0.0, e.scenario)

    return sorted(bad, key=badness)


__all__ = ["ClosedLoop", "assert_success", "format_outcome"]
