"""Training runs: the run configuration (``config``, ``presets``; torch-free), the run-directory
format (``rundir``; torch-, gymnasium- and fmpy-free), the training loop (``train``), policy
selection (``selection``), greedy evaluation (``evaluation``) and the training env's wrappers
(``wrappers``)."""
