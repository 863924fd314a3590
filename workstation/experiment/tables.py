"""The thesis's three result tables in markdown, our numbers beside the thesis's own.

- Table 6.1: single stem, linear push, per initial contact zone;
- Table 6.2: single stem, linear vs circular (all zones pooled);
- Table 6.3: cluster, linear vs circular (all zones pooled).

Cells read ``mean ± standard error`` over trials (the JSON keeps the std too); the thesis's
value (its own mean ± std) sits in the column after ours. Beside each table: the paired
differences between the controllers on the same scenes (workstation/experiment/analysis.py);
then the gamma sensitivity and, for a sweep, the robustness table. The thesis reports
real-robot numbers (plastic strawberries on wires, its own gamma and units: its max
displacement exceeds 1, so it was not on our [0, 1] scale): compare orderings between
controllers, not absolute values.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from workstation.experiment.analysis import comparisons, max_disp, paired, present, slips, slips_at
from workstation.experiment.metrics import standard_error, summarise
from workstation.experiment.results import CONTROLLERS, TrialResult

THESIS_TABLES = Path(__file__).with_name("thesis_tables.json")
NAMES = {"open-loop": "Open-loop", "pd": "PD", "dfpc": "d-FPC",
         "pd-rate": "No prediction (PD + d-FPC's velocity)", "dfpc-rate": "Rate only",
         "dfpc-pred": "Prediction only", "dfpc-tfm": "Thesis chain (TFM -> CLM -> d-FPC)",
         "dfpc-oracle": "d-FPC (oracle)", "pd-rate-oracle": "No prediction (oracle)",
         "dfpc-rate-oracle": "Rate only (oracle)", "dfpc-pred-oracle": "Prediction only (oracle)",
         "pfc": "PFC (turn model)", "pfc-fixed-gain": "PFC, one gain for every state",
         "pfc-no-drift": "PFC, no drift forecast"}
SHORT = {"open-loop": "open loop", "pd": "PD", "dfpc": "d-FPC", "pd-rate": "no prediction",
         "dfpc-rate": "rate only", "dfpc-pred": "prediction only", "dfpc-tfm": "thesis chain",
         "dfpc-oracle": "oracle", "pd-rate-oracle": "no prediction (oracle)",
         "dfpc-rate-oracle": "rate only (oracle)", "dfpc-pred-oracle": "prediction only (oracle)",
         "pfc": "PFC", "pfc-fixed-gain": "PFC one gain", "pfc-no-drift": "PFC no drift"}


def load_thesis(path: Path | None = None) -> dict[str, Any]:
    """The thesis's tables as data: ``path`` if given, else the copy packaged beside this module."""
    data: dict[str, Any] = json.loads((path or THESIS_TABLES).read_text())
    return data


def _thesis_cell(rows: Sequence[dict[str, Any]], match: dict[str, Any], metric: str) -> str:
    for r in rows:
        if all(r.get(k) == v for k, v in match.items()):
            value = r.get(metric)
            if value is None:
                return "-"
            return f"{value[0]:g} ± {value[1]:g}"
    return "-"


def _se(values: Sequence[float], digits: int) -> str:
    return f"{summarise(values).mean:.{digits}f} ± {standard_error(values):.{digits}f}"


def _ours(trials: Sequence[TrialResult], metric: str) -> str:
    if not trials:
        return "n/a"
    if metric == "max_disp":
        return _se([t.metrics.max_disp for t in trials], 3)
    if metric == "slips":
        return _se([float(t.metrics.slips) for t in trials], 1)
    if metric == "disp_integral":
        return _se([t.metrics.disp_integral for t in trials], 3)
    if metric == "action_integral":
        if trials[0].spec.controller == "open-loop":
            return "-"
        return _se([t.metrics.action_integral for t in trials], 2)
    if metric == "comp_ms":
        if trials[0].spec.controller == "open-loop":
            return "-"
        lat = summarise([t.latency_ms for t in trials])
        measured = [m for t in trials for m in t.measured_ms]
        tail = f" [{summarise(measured).mean:.2f}]" if measured else ""
        return f"{lat.mean:.2f}{tail}"
    if metric == "lost":
        return f"{sum(1 for t in trials if t.metrics.lost_contact)}/{len(trials)}"
    raise ValueError(metric)


def _table(title: str, key_name: str, keys: Sequence[Any], metrics: Sequence[tuple[str, str]],
           results: Sequence[TrialResult], select: Any, thesis_rows: Sequence[dict[str, Any]],
           thesis_key: str) -> str:
    head = ["Model", key_name]
    for label, _ in metrics:
        head += [label, "thesis"]
    head.append("Lost contact")
    lines = [f"**{title}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    controllers = [c for c in CONTROLLERS if any(r.spec.controller == c for r in results)]
    for c in controllers:
        first = True
        for k in keys:
            trials = [r for r in results if r.spec.controller == c and select(r, k)]
            if not trials:
                continue
            shown = k if isinstance(k, int) else str(k).capitalize()
            cells = [NAMES[c] if first else "", str(shown)]
            for _, m in metrics:
                thesis_metric = "comp_ms" if m == "comp_ms" else m
                cells += [_ours(trials, m),
                          _thesis_cell(thesis_rows, {"controller": c, thesis_key: k}, thesis_metric)]
            cells.append(_ours(trials, "lost"))
            lines.append("| " + " | ".join(cells) + " |")
            first = False
    return "\n".join(lines)


def _pm(value: float, se: float, digits: int) -> str:
    return f"{value:+.{digits}f} ± {se:.{digits}f}"


def _paired_table(title: str, key_name: str, keys: Sequence[Any], results: Sequence[TrialResult],
                  select: Any) -> str | None:
    """A - B on the same scenes, mean ± s.e., for every comparison and every key of one table."""
    pairs = comparisons(present(results))
    if not pairs:
        return None
    shown = [k if isinstance(k, int) else str(k).capitalize() for k in keys]
    head = ["A − B", *[f"max disp. {key_name} {k}" for k in shown], *[f"slips {key_name} {k}" for k in shown]]
    lines = [f"**{title}: paired differences on the same scenes (A − B, mean ± s.e.; negative: A lower)**",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, b in pairs:
        cells = [f"{SHORT[a]} − {SHORT[b]}"]
        for metric, digits in ((max_disp, 3), (slips, 1)):
            for k in keys:
                n, d, se = paired([r for r in results if select(r, k)], a, b, metric)
                cells.append(_pm(d, se, digits) if n else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gamma_table(results: Sequence[TrialResult], gammas: Sequence[float]) -> str | None:
    """Slip instances at each gamma, single stem linear push per zone, rescored from the same
    trials; then d-FPC's paired differences at each gamma."""
    res = [r for r in results if r.spec.scene == "single" and r.spec.trajectory == "linear"]
    if not res or not gammas:
        return None
    zones = sorted({r.spec.zone for r in res})
    head = ["Model (slips z" + " / z".join(map(str, zones)) + ")", *[f"gamma {g:g}/s" for g in gammas]]
    lines = ["**Gamma sensitivity: slip instances at several thresholds, the same trials rescored "
             "(single stem, linear push; mean per zone; A − B paired, mean ± s.e.)**", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    metrics = [slips_at(g) for g in gammas]
    for c in present(res):
        cells = [NAMES[c]]
        for metric in metrics:
            mine = [r for r in res if r.spec.controller == c]
            cells.append(" / ".join(f"{np.mean([metric(r) for r in mine if r.spec.zone == z]):.1f}"
                                    for z in zones))
        lines.append("| " + " | ".join(cells) + " |")
    for a, b in comparisons(present(res)):
        cells = [f"{SHORT[a]} − {SHORT[b]}"]
        for metric in metrics:
            parts = []
            for z in zones:
                n, d, se = paired([r for r in res if r.spec.zone == z], a, b, metric)
                parts.append(_pm(d, se, 1) if n else "n/a")
            cells.append(" / ".join(parts))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sweep_table(rows: Sequence[dict[str, Any]]) -> str:
    """The robustness sweep (analysis.sweep_rows): open loop, PD and the predictive laws that ran
    (d-FPC, PFC; d-FPC's columns when neither did) per plant variant, zones pooled, each law
    − PD paired, and whether law < PD < open loop."""
    laws = [c for c in ("dfpc", "pfc") if any(c in row["controllers"] for row in rows)] or ["dfpc"]
    head = ["Plant", "open loop max disp. / slips", "PD max disp. / slips"]
    for law in laws:
        name = SHORT[law]
        head += [f"{name} max disp. / slips", f"{name} − PD max disp.", f"{name} − PD slips",
                 f"{name} < PD < open loop"]
    lines = ["**Robustness sweep: one plant field at a time, zones pooled, mean ± s.e.; the same "
             "scenes for every value**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def means(row: dict[str, Any], c: str) -> str:
        m = row["controllers"].get(c)
        return (f"{m['max_disp_mean']:.3f} ± {m['max_disp_se']:.3f} / {m['slip_mean']:.1f} ± "
                f"{m['slip_se']:.1f}" if m else "-")

    for row in rows:
        cells = [f"`{row['variant']}`", means(row, "open-loop"), means(row, "pd")]
        for law in laws:
            cells.append(means(row, law))
            pair = next((p for p in row["paired"] if (p["a"], p["b"]) == (law, "pd")), None)
            cells += ([_pm(pair["max_disp_diff"], pair["max_disp_diff_se"], 3),
                       _pm(pair["slip_diff"], pair["slip_diff_se"], 1)] if pair else ["-", "-"])
            holds = row.get("ordering_holds" if law == "dfpc" else "pfc_ordering_holds")
            cells.append("-" if holds is None else ("yes" if holds else "**no**"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render_tables(results: Iterable[TrialResult], thesis: dict[str, Any] | None = None,
                  note: str | None = None, gammas: Sequence[float] = (), latency_note: str | None = None,
                  seed_note: str | None = None) -> str:
    """All three tables (those with any trials), each followed by its paired differences, then
    the gamma sensitivity, as one markdown string."""
    res = list(results)
    th = load_thesis() if thesis is None else thesis
    zones = sorted({r.spec.zone for r in res})
    trajs = [t for t in ("linear", "circular") if any(r.spec.trajectory == t for r in res)]
    out: list[str | None] = []
    for title, key_name, keys, trials, select, metrics, thesis_rows, thesis_key in _groups(
            res, zones, trajs, th):
        if trials:
            out.append(_table(title, key_name, keys, metrics, trials, select, thesis_rows, thesis_key))
            out.append(_paired_table(title.split(":")[0], key_name.split()[-1], keys, trials, select))
    out.append(gamma_table(res, gammas))
    notes = note or ("Ours: ground-truth s in the lockstep sim, mean ± standard error over trials (the "
                     "scenes are the same for every controller); thesis: real robot, mean ± std. "
                     + (latency_note or "Comp. time: the latency applied in sim time")
                     + " [measured mean wall-clock ms per step during the trials].")
    if seed_note:
        notes = f"{seed_note} {notes}"
    return "\n\n".join([*(t for t in out if t), notes]) + "\n"


_METRICS = [("Stem max disp.", "max_disp"), ("Stem slip instances", "slips"),
            ("Disp. integral", "disp_integral")]


def _groups(res: Sequence[TrialResult], zones: Sequence[int], trajs: Sequence[str],
            th: dict[str, Any]) -> list[tuple[Any, ...]]:
    """The three thesis tables: title, key column, keys, trials, selector, metrics, thesis rows."""
    by_zone = lambda r, k: r.spec.zone == k  # noqa: E731
    by_traj = lambda r, k: r.spec.trajectory == k  # noqa: E731
    action = [("Action integral", "action_integral")]
    return [
        ("Table 6.1: single stem, linear push, per initial contact zone", "Contact zone", zones,
         [r for r in res if r.spec.scene == "single" and r.spec.trajectory == "linear"], by_zone,
         [*_METRICS, *action, ("Comp. time (ms)", "comp_ms")], th.get("table_6_1_single_stem_linear", []),
         "zone"),
        ("Table 6.2: single stem, linear vs circular trajectories (zones pooled)", "Robot trajectory", trajs,
         [r for r in res if r.spec.scene == "single"], by_traj, [*_METRICS, *action],
         th.get("table_6_2_linear_vs_circular", []), "trajectory"),
        ("Table 6.3: cluster of strawberries (zones pooled)", "Robot trajectory", trajs,
         [r for r in res if r.spec.scene == "cluster"], by_traj, _METRICS,
         th.get("table_6_3_cluster", []), "trajectory"),
    ]
