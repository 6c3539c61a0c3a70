"""Shared fixtures: the repository root and the CLI binary the Python results are compared with.

The CLI is `$QUBE_BIN` if set, else the newest of target/{release,debug}/qube (build it with
`cargo build --bin qube`; CI's `cargo test --workspace` builds target/debug/qube). Compare a
wheel with a CLI of the same cargo profile when timing (`.ci/run` builds both as `dev`).
"""

import json
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _find_cli():
    env = os.environ.get("QUBE_BIN")
    if env:
        return pathlib.Path(env)
    found = [ROOT / "target" / p / "qube" for p in ("release", "debug")]
    found = [p for p in found if p.exists()]
    if not found:
        return None
    return max(found, key=lambda p: p.stat().st_mtime)


@pytest.fixture(scope="session")
def root():
    return ROOT


@pytest.fixture(scope="session")
def cli():
    exe = _find_cli()
    if exe is None:
        pytest.fail("no qube CLI: build it with `cargo build --bin qube` or set QUBE_BIN")

    def run(*args, check=True):
        p = subprocess.run(
            [str(exe), *map(str, args)], cwd=ROOT, capture_output=True, text=True
        )
        if check and p.returncode != 0:
            raise AssertionError(f"qube {' '.join(map(str, args))}: {p.stderr.strip()}")
        return p

    def run_json(*args):
        return json.loads(run(*args, "--json").stdout)

    run.json = run_json
    run.exe = exe
    return run


@pytest.fixture(autouse=True)
def _at_root(monkeypatch):
    """Scenario paths in the tests are relative to the repository root, as for the CLI."""
    monkeypatch.chdir(ROOT)
