"""qube: optimisation-based control of the Quanser QUBE-Servo 2, from Python.

A thin front end of the qube Rust crates (the same code the ``qube`` CLI runs, so the results
are bit-identical to the CLI's):

- ``Params`` (load, save, edit), ``linearize``, ``designs``;
- ``fhocp(problem=, params=, init=)`` and ``min_time(...)`` -> ``Trajectory`` (numpy arrays,
  status, cost, KKT residuals);
- ``run(scenario)`` / ``simulate(scenario, controller=f)`` -> trace arrays and summary dict,
  with a Python callable as the controller inside the supervisor and safety layer;
- ``campaign(file, runs=, threads=)`` -> aggregate and per-run outcomes;
- ``read_log(path)`` -> every channel of an MCAP log as arrays.

Errors raise a subclass of ``QubeError`` with the CLI's one-line message, by kind:

- ``ConfigError``: a file, key or setting is wrong (bad TOML, unknown key, value out of range,
  a controller stack that cannot be built from the scenario);
- ``FileError``: a file cannot be read or written (missing, not a regular file, too large,
  not an MCAP log);
- ``SolverError``: a design or solve failed on valid settings (no stabilising Riccati
  solution, a minimum-time search that cannot start, bounded numerics); an FHOCP that does
  not converge is its ``Trajectory.status``, not an error;
- ``RunError``: a run failed once started (the device, a campaign's runs or threads).

``except qube.QubeError`` catches them all. Bad arguments of a call (an unknown ``slot``, a
``params`` that is neither ``Params`` nor a path) raise ``ValueError``. Long calls release
the GIL.
"""

from ._qube import (
    ConfigError,
    ControlInput,
    FileError,
    Params,
    QubeError,
    RunError,
    SolverError,
    Trajectory,
    campaign,
    designs,
    fhocp,
    linearize,
    min_time,
    read_log,
    run,
    simulate,
)

__all__ = [
    "ConfigError",
    "ControlInput",
    "FileError",
    "Params",
    "QubeError",
    "RunError",
    "SolverError",
    "Trajectory",
    "campaign",
    "designs",
    "fhocp",
    "linearize",
    "min_time",
    "read_log",
    "run",
    "simulate",
]
