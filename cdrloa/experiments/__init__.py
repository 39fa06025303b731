"""Experiments built on training and validation: the paper's section-5 reproduction
(``reproduce``) and sweeps over configuration keys (``sweep``)."""
