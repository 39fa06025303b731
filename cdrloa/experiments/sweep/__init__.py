"""``cdrloa sweep SWEEP.toml``: a grid or random search over configuration keys × seeds.

A sweep file::

    name = "lr-x-reward"          # default: the file's name
    base = "smoke"                # a preset, or a run configuration TOML (relative to this file)
    seeds = 3                     # seeds 0, 1, 2 (or a list: [0, 7])
    search = "grid"               # or "random", with samples = N and seed = S
    episodes = 40                 # a single value: the same in every trial
    agent.lr = [1e-3, 5e-4]       # a list: the candidates of a swept key
    env.reward = ["basic", "comprehensive"]

    [validation]                  # optional: each trial's policy is validated in closed loop
    scenarios = "random:100:7"    # and the configurations are ranked by its success rate
    disturbance = "off"
    families = []

Every key that is not a sweep setting (``name``, ``base``, ``seeds``, ``search``, ``samples``,
``seed``, ``validation``) is a run configuration key, dotted for the ``agent`` and ``env``
tables: a list gives its candidates (a list-valued setting such as ``eval_seeds``: a list of
lists), anything else is fixed. ``search = "random"`` draws ``samples`` distinct
configurations (with ``seed``) from the candidate lists and from ``{ uniform = [a, b] }``,
``{ loguniform = [a, b] }`` or ``{ randint = [a, b] }`` (both ends included).

Layout of ``OUT``: ``trials/c<k>-s<seed>/`` (an ordinary run directory per configuration k and
seed: a finished trial is reused, a partial one resumed from its checkpoint, so a sweep can be
stopped and run again), ``sweep.json`` (the trials), ``trials.csv``, ``summary.md`` and
``summary.csv`` (the configurations ranked: by the median episode of reliable success, or by
validation success when a validation set is configured), ``summary.png``, ``errors/``
(traceback of each failed trial) and, with ``--backend ray``, ``tune/`` (the Ray Tune
experiment: results and checkpoints, restored when the same sweep is run again).

A failed trial does not stop the others; it is reported with its error and ``cdrloa sweep``
exits 1 once all trials have finished.
"""

from .execution import SweepOutcome, run_sweep, run_trial
from .spec import Sweep, Trial, Validation, load_sweep, parse_sweep

__all__ = [
    "Sweep",
    "SweepOutcome",
    "Trial",
    "Validation",
    "load_sweep",
    "parse_sweep",
    "run_sweep",
    "run_trial",
]
