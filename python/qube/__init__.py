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

Errors raise ``QubeError`` with the CLI's one-line message. Long calls release the GIL.
"""

from ._qube import (
    ControlInput,
    Params,
    QubeError,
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
    "ControlInput",
    "Params",
    "QubeError",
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
