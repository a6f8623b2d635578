"""Plot one fault scenario of the simulator (the figure in docs/simulator.md).

    python docs/figures/plot_fault_scenario.py   # writes docs/figures/fault_scenario.png
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dsebench.grid_models.dynamics import Fault, GridModel  # noqa: E402
from dsebench.grid_models.io import load_case  # noqa: E402
from dsebench.grid_models.simulate import Scenario, simulate  # noqa: E402


def main():
    model = GridModel(load_case("ieee39"))
    scen = Scenario(fault=Fault(branch="16-17", location=0.3), t_fault=1.0, t_clear=1.1, trip=True)
    res = simulate(model, [scen], duration=10.0)
    t = res.t
    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for bus in (12, 16, 28, 39):
        k = bus - 1
        ax[0, 0].plot(t, res.v[0, :, k], label=f"bus {bus:02d}")
        ax[0, 1].plot(t, res.f[0, :, k] * model.case.frequency_hz, label=f"bus {bus:02d}")
        ax[0, 2].plot(t, res.theta_deg[0, :, k], label=f"bus {bus:02d}")
    x = res.states[0]
    for name in ("G01", "G05", "G09"):
        g = model.gen_names.index(name)
        ax[1, 0].plot(t, x[:, model.idx["omega"][g]], label=name)
        ax[1, 1].plot(t, np.rad2deg(x[:, model.idx["delta"][g]]), label=name)
        ax[1, 2].plot(t, x[:, model.idx["psifd"][g]], label=f"psifd {name}")
    titles = ["V [p.u.]", "f [Hz]", "theta [deg]", "omega [p.u.]", "delta [deg]", "psi_fd [p.u.]"]
    for a, title in zip(ax.flat, titles):
        a.set_title(title)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    for a in ax[1]:
        a.set_xlabel("t [s]")
    fig.suptitle("IEEE 39-bus: fault on line 16-17 at 30 %, t = 1.0 s, cleared after 100 ms by opening the line")
    fig.tight_layout()
    out = Path(__file__).with_name("fault_scenario.png")
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
