"""Every Python result against the CLI's for the same input.

FHOCP: cost and trajectory bit-identical (the CLI's trajectory file read back exactly);
scenario runs: the trace hash identical; campaigns: the aggregate identical apart from the
wall-clock fields; errors: the same one-line message. Plus the Python controller in a
closed loop (outcome and rate) and the binding's overhead on the FHOCP solve.
"""

import json
import math
import statistics
import time

import numpy as np
import pytest

import qube

SWINGUP = "scenarios/swingup.toml"
BALANCE = "scenarios/balance_fd_lqr.toml"
CAMPAIGN = "scenarios/campaigns/balance_fd_lqr.toml"


# ---------------------------------------------------------------- params, linearisation, designs


def test_params_roundtrip_edit_and_errors(tmp_path, root, cli):
    p = qube.Params()
    assert p.Km == pytest.approx(0.042)
    assert p.to_toml() == cli("params").stdout
    p.Jp = p.Jp * 1.1
    f = tmp_path / "p.toml"
    p.save(f)
    q = qube.Params.load(f)
    assert q == p and q.Jp == p.Jp
    assert cli("params", "--params", f).stdout == q.to_toml()
    assert qube.Params(Km=0.05).Km == 0.05
    with pytest.raises(qube.QubeError, match="Rm = -1"):
        p.Rm = -1.0
    with pytest.raises(AttributeError):
        p.nonsense = 1.0
    # A bad file: the CLI's one line, without its "error: " prefix.
    bad = tmp_path / "bad.toml"
    bad.write_text(qube.Params().to_toml().replace("Rm = 8.4", "Rm = -8.4"))
    err = cli("params", "--params", bad, check=False).stderr.strip()
    with pytest.raises(qube.QubeError) as e:
        qube.Params.load(bad)
    assert err == f"error: {e.value}"


def test_errors_are_qube_errors_by_kind(tmp_path):
    """Each kind of failure raises its subclass of QubeError: `except qube.ConfigError` and
    `except qube.QubeError` both catch a bad setting, and so on for each kind."""
    bad = tmp_path / "bad.toml"
    bad.write_text(qube.Params().to_toml().replace("Rm = 8.4", "Rm = -8.4"))
    no_fit = tmp_path / "design.toml"
    # Valid settings (in range) whose design fails: no 0 dB crossing of this PID's loop.
    no_fit.write_text("[pid]\nkp = 1e-6\nki = 1e-6\nkd = 1e-6\n")
    cases = [
        (lambda: qube.Params.load(bad), qube.ConfigError),
        (lambda: qube.Params().__setattr__("Rm", -1.0), qube.ConfigError),
        (lambda: qube.fhocp(problem={"horizon": -1.0}), qube.ConfigError),
        (lambda: qube.run(bad), qube.ConfigError),
        (lambda: qube.Params.load(tmp_path / "missing.toml"), qube.FileError),
        (lambda: qube.read_log(bad), qube.FileError),
        (lambda: qube.designs(design=no_fit), qube.SolverError),
    ]
    kinds = (qube.ConfigError, qube.FileError, qube.SolverError, qube.RunError)
    for call, kind in cases:
        try:
            call()
        except kind as e:
            assert isinstance(e, qube.QubeError) and str(e)
        else:
            pytest.fail(f"{kind.__name__} expected")
        try:
            call()
        except qube.QubeError as e:
            assert type(e) is kind, f"{type(e).__name__}: {e}"
            assert [k for k in kinds if isinstance(e, k)] == [kind]
        else:
            pytest.fail(f"{kind.__name__} expected")
    for k in kinds:
        assert issubclass(k, qube.QubeError) and k.__name__ in qube.__all__
    try:
        qube.Params.load(bad)
    except qube.ConfigError as e:
        assert "Rm" in str(e)


def test_linearize_and_designs_match_cli(cli):
    for at in ("down", "up"):
        ref = cli.json("linearize", "--at", at)
        lin = qube.linearize(at)
        assert lin["A"].shape == (4, 4)
        assert np.array_equal(lin["A"], np.array(ref["A"]))
        assert np.array_equal(lin["B"], np.array(ref["B"])[:, 0])
        poles = np.array([complex(*z) for z in ref["poles"]])
        assert np.array_equal(lin["poles"], poles)
    ref = cli.json("design")
    d = qube.designs()
    assert d == ref
    assert len(d["lqr"]["K"]) == 4


# ---------------------------------------------------------------- FHOCP


def test_fhocp_bit_identical_to_cli(tmp_path, cli):
    out = tmp_path / "traj.json"
    cli("fhocp", "--quiet", "--out", out)
    ref = json.loads(out.read_text())
    tr = qube.fhocp()
    assert tr.converged, tr.status
    assert tr.cost == ref["cost"]
    assert np.array_equal(tr.u, np.array(ref["u"]))
    assert np.array_equal(tr.x, np.array(ref["x"]))
    assert np.array_equal(tr.t, np.array(ref["t"]))
    assert np.array_equal(tr.resim["x"], np.array(ref["resim"]["x"]))
    assert tr.kkt == ref["kkt"] and tr.iterations == ref["iterations"]
    assert abs(tr.cost - 2680.106) < 1e-3
    # The Python side writes the same file (up to the measured solve time).
    mine = tmp_path / "mine.json"
    tr.save(mine)
    a, b = json.loads(mine.read_text()), ref
    a.pop("solve_time_s"), b.pop("solve_time_s")
    assert a == b


def test_fhocp_variant_and_warm_start(tmp_path, cli):
    # Another problem (dict form here, the same keys as a problem file) and parameters.
    prob = {"horizon": 1.2, "intervals": 60, "voltage_max": 8.0, "weights": {"voltage": 2.0}}
    f = tmp_path / "prob.toml"
    f.write_text(
        "horizon = 1.2\nintervals = 60\nvoltage_max = 8.0\n[weights]\nvoltage = 2.0\n"
    )
    params = qube.Params(Jp=1.8e-5)
    pf = tmp_path / "p.toml"
    params.save(pf)
    out = tmp_path / "v.json"
    cli("fhocp", "--quiet", "--problem", f, "--params", pf, "--init", "zero", "--out", out)
    ref = json.loads(out.read_text())
    tr = qube.fhocp(problem=prob, params=params, init="zero")
    assert tr.cost == ref["cost"] and np.array_equal(tr.u, np.array(ref["u"]))
    assert np.max(np.abs(tr.u)) <= 8.0 + 1e-9
    warm = qube.fhocp(problem=str(f), params=str(pf), init=tr)
    assert warm.converged and warm.iterations <= 3
    with pytest.raises(qube.QubeError, match="horizon"):
        qube.fhocp(problem={"horizon": -1.0})


def test_mat_and_npz_exports_read_by_scipy_and_numpy(tmp_path, cli):
    """The .mat and .npz of `qube fhocp` read by independent readers (SciPy's loadmat, NumPy's
    load): names, shapes and values against the JSON export of the same (deterministic) solve."""
    import scipy.io

    files = {}
    for ext in ("json", "mat", "npz"):
        files[ext] = tmp_path / f"traj.{ext}"
        cli("fhocp", "--quiet", "--out", files[ext])
    ref = json.loads(files["json"].read_text())
    n = len(ref["u"])
    t, u, x = np.array(ref["t"]), np.array(ref["u"]), np.array(ref["x"])
    rs = ref["resim"]
    rt, ru, rx = np.array(rs["t"]), np.array(rs["u"]), np.array(rs["x"])
    assert n == 250 and x.shape == (n + 1, 4) and rx.shape == (10 * n + 1, 4)
    # Three solves of one problem: everything but the measured solve time is the same.
    solver_keys = ("status", "cost", "iterations", "kkt", "init", "qp_solver")

    # As MATLAB's `load` sees it: every variable a 2-D matrix (shapes), structs as records.
    m = scipy.io.loadmat(files["mat"])
    names = {k for k in m if not k.startswith("__")}
    assert names == {
        "t", "u", "x", "u_ts", "resim_t", "resim_u", "resim_x",
        "params", "problem", "solver", "meta_json",
    }, names
    shapes = {k: np.shape(m[k]) for k in ("t", "u", "x", "u_ts", "resim_t", "resim_u", "resim_x")}
    assert shapes == {
        "t": (n + 1, 1), "u": (n, 1), "x": (n + 1, 4), "u_ts": (n, 2),
        "resim_t": (10 * n + 1, 1), "resim_u": (10 * n, 1), "resim_x": (10 * n + 1, 4),
    }, shapes
    for k, v in (("t", t), ("u", u), ("resim_t", rt), ("resim_u", ru)):
        assert np.array_equal(m[k][:, 0], v), k
    assert np.array_equal(m["x"], x) and np.array_equal(m["resim_x"], rx)
    # The From Workspace matrix [t u]: times of the N intervals' starts, the held voltages.
    assert np.array_equal(m["u_ts"], np.column_stack([t[:n], u]))
    # The structs with scalars as Python values (scipy's `simplify_cells`).
    m = scipy.io.loadmat(files["mat"], simplify_cells=True)
    for k, v in ref["params"].items():
        assert m["params"][k] == v, k
    assert m["problem"]["horizon"] == ref["problem"]["horizon"] == 5.0
    assert m["problem"]["voltage_max"] == ref["problem"]["voltage_max"]
    assert m["problem"]["weights"]["voltage"] == ref["problem"]["weights"]["voltage"]
    assert ref["status"] == "Solved"
    assert {k: m["solver"][k] for k in solver_keys} == {k: ref[k] for k in solver_keys}
    meta = json.loads(m["meta_json"])
    assert meta["params"] == ref["params"] and meta["problem"] == ref["problem"]
    assert {k: meta[k] for k in solver_keys} == {k: ref[k] for k in solver_keys}

    with np.load(files["npz"]) as z:
        assert {"t", "u", "x", "resim_t", "resim_u", "resim_x", "meta_json"} <= set(z.files)
        assert z["t"].shape == (n + 1,) and z["u"].shape == (n,) and z["x"].shape == (n + 1, 4)
        assert np.array_equal(z["t"], t) and np.array_equal(z["u"], u)
        assert np.array_equal(z["x"], x) and np.array_equal(z["resim_x"], rx)
        assert np.array_equal(z["resim_t"], rt) and np.array_equal(z["resim_u"], ru)
        for k, v in ref["params"].items():
            assert z[f"params.{k}"] == v, k
        assert z["cost"] == ref["cost"] and z["kkt.stationarity"] == ref["kkt"]["stationarity"]
        assert z["problem.weights.voltage"] == ref["problem"]["weights"]["voltage"]
        meta = json.loads(z["meta_json"].tobytes())
        assert meta["params"] == ref["params"] and meta["problem"] == ref["problem"]


def test_min_time_matches_cli(cli):
    ref = cli.json("fhocp", "--quiet", "--min-time")
    tr = qube.min_time()
    assert tr.min_time_s == ref["min_time_s"] and tr.cost == ref["cost"]
    assert abs(tr.min_time_s - 0.403) < 0.005


def test_fhocp_overhead_within_5_percent(cli):
    """Python wall time of `fhocp()` against the CLI's solve time (same cargo profile)."""
    py, inner, cl = [], [], []
    for _ in range(7):
        t0 = time.perf_counter()
        tr = qube.fhocp()
        py.append(time.perf_counter() - t0)
        inner.append(tr.solve_time_s)
        cl.append(cli.json("fhocp", "--quiet")["solve_time_s"])
    best_py, best_cli = min(py), min(cl)
    print(
        f"\nfhocp: python wall min {best_py * 1e3:.2f} ms (median {statistics.median(py) * 1e3:.2f}),"
        f" its solver time min {min(inner) * 1e3:.2f} ms,"
        f" CLI solve time min {best_cli * 1e3:.2f} ms (median {statistics.median(cl) * 1e3:.2f})"
    )
    # The figure against the CLI is printed above (separate processes, so it moves with the
    # machine's load); what is asserted is the binding's own overhead, measured within the same
    # call: Python wall time minus the solver's time, within 5 % of the solve.
    overhead = min(p - i for p, i in zip(py, inner))
    assert overhead <= 0.05 * min(inner), (overhead, min(inner), best_cli)


# ---------------------------------------------------------------- scenario runs and logs


def test_run_trace_hash_identical_to_cli(tmp_path, cli):
    log = tmp_path / "swingup.mcap"
    ref = cli.json("run", SWINGUP, "--no-plot", "--out", log)
    r = qube.run(SWINGUP)
    assert r["trace_hash"] == ref["trace_hash"]
    s = r["summary"]
    for k in ("caught", "t_catch_s", "max_abs_theta_deg", "max_abs_v", "ticks", "transitions"):
        assert s[k] == ref[k], k
    tr = r["trace"]
    n = s["ticks"]
    assert tr["x"].shape == (n, 4) and tr["t"].shape == (n,)
    assert s["caught"] and tr["mode"][-1] == "balance"
    # The CLI's log, read back: every channel as arrays, the command the same bits.
    lg = qube.read_log(log)
    ch = lg["channels"]
    assert {"/measurement", "/command", "/estimate", "/mode", "/transition"} <= set(ch)
    assert np.array_equal(ch["/command"]["v_applied"], tr["v_applied"])
    assert np.array_equal(ch["/true_state"]["theta"], tr["x"][:, 0])
    assert ch["/transition"]["to"][0] == s["transitions"][0]["to"]
    assert json.loads(lg["metadata"]["run_summary"]["json"])["trace_hash"] == ref["trace_hash"]
    assert not lg["truncated"]


def test_run_duration_and_errors(tmp_path, cli):
    r = qube.run(BALANCE, duration=1.0)
    assert r["summary"]["ticks"] == 500
    ref = cli.json("run", BALANCE, "--no-plot", "--duration", "1", "--out", tmp_path / "b.mcap")
    assert r["trace_hash"] == ref["trace_hash"]
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = -1.0\n')
    err = cli("run", bad, "--no-plot", check=False).stderr.strip()
    with pytest.raises(qube.QubeError) as e:
        qube.run(bad)
    assert err == f"error: {e.value}"


class Lqr:
    """The report's LQR written in Python: u = -K (x - [theta_ref, pi, 0, 0])."""

    def __init__(self):
        self.k = qube.designs()["lqr"]["K"]
        self.calls = 0
        self.engaged = 0

    def engage(self, x, t):
        self.engaged += 1

    def update(self, inp):
        self.calls += 1
        x = inp.x
        e = (x[0] - inp.theta_ref, x[1] - math.pi, x[2], x[3])
        return -sum(ki * ei for ki, ei in zip(self.k, e))


def test_python_controller_balances_10_s():
    c = Lqr()
    t0 = time.perf_counter()
    r = qube.simulate(BALANCE, controller=c, slot="balance")
    wall = time.perf_counter() - t0
    s = r["summary"]
    print(f"\npython controller: {s['ticks']} ticks in {wall:.2f} s = {s['ticks'] / wall:.0f} ticks/s")
    assert r["controller_error"] is None
    # The scenario's stabiliser catches; the balance slot (Python) runs once it has settled.
    in_balance = sum(m == "balance" for m in r["trace"]["mode"])
    assert s["ticks"] == 5000 and c.calls == in_balance > 4500 and c.engaged == 1
    assert s["end"] == "completed" or s["end"] == "Completed" or "omplete" in str(s["end"])
    assert s["final_alpha_err_deg"] is not None and s["final_alpha_err_deg"] < 1.0
    assert s["max_abs_theta_deg"] < 30.0 and s["max_abs_v"] <= 10.0
    assert not s["faults"]
    # The same law in Rust (the scenario's stabiliser) balances the same way.
    ref = qube.run(BALANCE)["summary"]
    assert abs(s["max_abs_theta_deg"] - ref["max_abs_theta_deg"]) < 1.0


def test_python_controller_failure_falls_back_to_stabiliser():
    def broken(inp):
        if inp.t > 1.0:
            raise RuntimeError("prototype bug")
        return 0.0 if inp.t < 0.0 else Lqr().update(inp)

    r = qube.simulate(BALANCE, controller=broken, slot="balance", duration=3.0)
    assert r["controller_error"] == "RuntimeError: prototype bug"
    s = r["summary"]
    assert any(t["reason"].startswith("controller_failed") or "fail" in t["reason"] for t in s["transitions"])
    assert s["final_alpha_err_deg"] is not None and s["final_alpha_err_deg"] < 2.0
    assert not s["faults"]
    with pytest.raises(ValueError, match="slot"):
        qube.simulate(BALANCE, controller=broken, slot="nowhere")


# ---------------------------------------------------------------- campaigns


def test_campaign_aggregate_identical_to_cli(tmp_path, cli):
    ref = cli.json("campaign", CAMPAIGN, "--runs", "8", "--threads", "2", "--quiet", "--out", tmp_path)
    r = qube.campaign(CAMPAIGN, runs=8, threads=1)
    a = dict(r["aggregate"])
    for k in ("wall_s", "tick_us_p99_max", "tick_us_max", "failures"):
        a.pop(k), ref.pop(k)
    assert a == ref
    outs = r["outcomes"]
    assert [o["index"] for o in outs] == list(range(8))
    assert sum(o["success"] for o in outs) == r["aggregate"]["successes"]
    shard = json.loads((tmp_path / "result.json").read_text())["outcomes"]
    assert [o["trace_hash"] for o in outs] == [o["trace_hash"] for o in shard]


def test_campaign_with_python_controller():
    r = qube.campaign(CAMPAIGN, runs=2, threads=2, controller=Lqr(), slot="balance")
    assert r["controller_error"] is None
    assert r["aggregate"]["runs"] == 2
    assert all(o["safe"] for o in r["outcomes"])


def test_notebook_example_runs(tmp_path, root):
    """The notebook-style example runs end to end (the plot only with matplotlib)."""
    import subprocess
    import sys

    out = tmp_path / "fig.png"
    p = subprocess.run(
        [sys.executable, str(root / "python" / "examples" / "fhocp_figure.py"), str(out)],
        cwd=root, capture_output=True, text=True,
    )
    assert p.returncode == 0, p.stderr
    assert "caught True" in p.stdout
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        pytest.skip("matplotlib is not installed: the figure is not drawn")
    assert out.stat().st_size > 10_000
