"""Figures like thesis Fig. 6.4: stem location over time for each controller on the same
scene (a), and the magnitude of the control action |A_t| (b)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from workstation.experiment.results import CONTROLLERS, TrialResult

COLOURS = {"open-loop": "tab:red", "pd": "tab:blue", "dfpc": "tab:green", "dfpc-oracle": "tab:purple"}
ZONE_STYLES = {1: "-", 2: "--", 3: ":"}
NAMES = {"open-loop": "open loop", "pd": "PD", "dfpc": "d-FPC", "dfpc-oracle": "d-FPC oracle"}


def plot_fig_6_4(results: Sequence[TrialResult], path: Path, title: str) -> Path:
    """One figure: every controller on the scenes in ``results`` (one line style per zone)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_a) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for r in sorted(results, key=lambda r: (r.spec.zone, CONTROLLERS.index(r.spec.controller))):
        c, z = r.spec.controller, r.spec.zone
        s = [float("nan") if v is None else v for v in r.s_true]
        style = ZONE_STYLES.get(z, "-")
        ax_s.plot(r.t_s, s, style, color=COLOURS[c], label=f"{NAMES[c]} (zone {z})", lw=1.4)
        first = r.metrics.first_contact_s
        mask = [t >= first for t in r.t_s] if r.metrics.contact else [False] * len(r.t_s)
        mag = [abs(a) if m else float("nan") for a, m in zip(r.action_rad_s, mask, strict=True)]
        ax_a.plot(r.t_s, mag, style, color=COLOURS[c], lw=1.2)
    ax_s.set_ylabel("stem location s (0 base, 1 tip)")
    ax_s.set_ylim(-0.02, 1.02)
    ax_s.set_title(title)
    ax_s.grid(alpha=0.3)
    ax_s.legend(fontsize=7, ncol=2)
    ax_a.set_ylabel("|A_t| (rad/s)")
    ax_a.set_xlabel("time since push start (s)")
    ax_a.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(results: Iterable[TrialResult], out_dir: Path) -> list[Path]:
    """Per trajectory and scene: repeat 0 of zones 1 and 2 (the thesis's Trial-1 and Trial-2),
    or whichever zones ran; every controller on those same scenes."""
    res = list(results)
    written = []
    for trajectory in ("linear", "circular"):
        for scene in ("single", "cluster"):
            chosen = [r for r in res if r.spec.trajectory == trajectory and r.spec.scene == scene
                      and r.spec.repeat == 0]
            zones = sorted({r.spec.zone for r in chosen})
            zones = [z for z in zones if z in (1, 2)] or zones[:2]
            chosen = [r for r in chosen if r.spec.zone in zones]
            if not chosen:
                continue
            title = (f"{scene} stem{'s' if scene == 'cluster' else ''}, {trajectory} push: "
                     f"zones {', '.join(map(str, zones))} (repeat 0)")
            written.append(plot_fig_6_4(chosen, out_dir / f"fig_6_4_{scene}_{trajectory}.png", title))
    return written
