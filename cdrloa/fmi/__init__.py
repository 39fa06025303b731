"""FMI 2.0 / 3.0 co-simulation FMUs from Python: the generic wrapper (``fmu``), the process-wide
sharing of extractions (``extraction``), the FMI 2 log router (``fmi2_log``) and the builder of
this project's FMUs from ``fmu_build/`` (``builder``). Nothing here knows the vessel."""
