# %% [markdown]
# # The optimal swing-up (report section 12, Figs. 51 and 52) from Python
#
# Solve the report's finite-horizon optimal control problem (5 s horizon, voltage held for
# 10 integration steps, |V| <= 10 V, |theta| <= 120 deg), plot the optimised voltage
# (Fig. 51), then replay it open loop on the simulator with the LQR catching at the top
# (`scenarios/swingup_fhocp.toml`, Fig. 52). Run it as a script from the repository root
# (`python python/examples/fhocp_figure.py [OUT.png]`) or cell by cell in a notebook.

# %%
import pathlib
import sys

import numpy as np

import qube

root = pathlib.Path(__file__).resolve().parents[2] if "__file__" in globals() else pathlib.Path.cwd()
out = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 and not sys.argv[1].startswith("-") else root / "out" / "fhocp_figure.png"

# %% the FHOCP, as `qube fhocp`
tr = qube.fhocp()
print(tr)
print("KKT residuals", tr.kkt)
print(f"max |V| {np.max(np.abs(tr.u)):.3f} V, max |theta| {np.degrees(np.max(np.abs(tr.x[:, 0]))):.1f} deg")

# %% the replay with the LQR catch (the scenario replays the shipped trajectory file)
run = qube.run(root / "scenarios" / "swingup_fhocp.toml", duration=8.0)
s, trace = run["summary"], run["trace"]
print(f"caught {s['caught']} at {s['t_catch_s']} s, max |theta| {s['max_abs_theta_deg']:.1f} deg, max |V| {s['max_abs_v']:.2f} V")

# %% the figures
try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:  # the computation above stands without the plot
    print("matplotlib is not installed: no figure")
    sys.exit(0)

fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=False)
ax[0].step(tr.t[:-1], tr.u, where="post", color="tab:red")
ax[0].set_ylabel("V [V]")
ax[0].set_title(f"Fig. 51: FHOCP optimised voltage (cost {tr.cost:.1f}, {tr.status})")
ax[1].plot(tr.t, np.degrees(tr.x[:, 0]), label=r"$\theta$ (FHOCP)")
ax[1].plot(tr.t, np.degrees(tr.x[:, 1]), label=r"$\alpha$ (FHOCP)")
ax[1].set_ylabel("angle [deg]")
ax[1].legend(loc="lower right")
t = trace["t"]
ax[2].plot(t, np.degrees(trace["x"][:, 0]), label=r"$\theta$")
ax[2].plot(t, np.degrees(trace["x"][:, 1]), label=r"$\alpha$")
ax[2].plot(t, trace["v_applied"] * 10, label="10 V [V]", alpha=0.5)
if s["t_catch_s"] is not None:
    ax[2].axvline(s["t_catch_s"], color="k", ls=":", label="catch (LQR)")
ax[2].set_xlabel("t [s]")
ax[2].set_ylabel("deg")
ax[2].set_title("Fig. 52: replay on the simulator, LQR + filtered derivative after the catch")
ax[2].legend(loc="lower right")
fig.tight_layout()
out.parent.mkdir(parents=True, exist_ok=True)
fig.savefig(out, dpi=100)
print(f"figure {out}")
