"""The sweep's report: yield, worst cases with their `press run` rerun, plots.

``yield`` is the share of all cases (failed and lost ones included, as not
within) that meet the sweep's criterion (rig/sweep/case.py ``within``: every
counted dwell complete and RUNNING, its metric <= max_counts; default the
controller's dwell max within +-1 count).  The worst cases are the failed
ones first, then by the metric, largest first; each is listed with the
command that reruns it as a normal `press run` (the same files with
``--set`` overrides, ``--rpm`` and the profile's crank speed, the noise seed,
the fault plans with the case's injector seed): the bench and the
separate-process lockstep run give the same telemetry (without faults; with
injected drops, ticks near an expired wall-clock deadline may differ).

``report.png``: the metric against each swept numeric parameter (one dot per
case, failed cases as red crosses at the top), a heat map of the worst metric
per cell when exactly two grid/list parameters are swept (a Kp x Ki grid), and
the histogram of the metric with the yield.
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path

import numpy as np

from .overrides import default_files


def yield_of(rows: list[dict]) -> tuple[int, int]:
    return sum(1 for r in rows if r.get("within")), len(rows)


def _metric(r: dict, metric: str):
    v = r.get(metric)
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


def worst(rows: list[dict], metric: str, n: int = 10) -> list[dict]:
    def key(r):
        bad = r.get("status") != "ok"
        m = _metric(r, metric)
        return (0 if bad else 1, -(m if m is not None else math.inf), r["index"])
    return sorted(rows, key=key)[:n]


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def rerun_command(sweep, case: dict) -> str:
    parts = ["press", "run", "--name", f"{sweep.name}-{case['id']}", "--cycles", str(case["cycles"]),
             "--seed", str(case["noise_seed"])]
    defaults = default_files()
    for kind, flag in (("machine", "--machine"), ("profile", "--profile"), ("controller", "--controller-config")):
        if Path(sweep.files[kind]).resolve() != defaults[kind].resolve():
            parts += [flag, str(sweep.files[kind])]
    for key, v in case["sets"]:
        parts += ["--set", f"{key}={_fmt(v)}"]
    if case["rpm"] is not None:
        parts += ["--rpm", _fmt(case["rpm"]), "--set", f"profile.crank_speed_rpm={_fmt(case['rpm'])}"]
    faults = case.get("faults") or {}
    for node in ("firmware", "plant"):
        if node in faults:
            parts += [f"--inject-{node}", faults[node]["path"]]
    if faults:
        parts += ["--inject-seed", str(case["inject_seed"])]
    parts += ["--no-plots"]
    return shlex.join(parts)


def text_report(sweep, rows: list[dict], run_info: dict, n_worst: int = 10) -> str:
    metric = sweep.yield_metric
    ok, total = yield_of(rows)
    failed = [r for r in rows if r.get("status") != "ok"]
    lines = [f"sweep {sweep.name}: {sweep.path}", f"cases: {total} ({len(failed)} failed or lost), "
             f"{sweep.cycles} cycles each ({sweep.skip_cycles} not counted), seed {sweep.seed}",
             f"yield: {ok}/{total} = {100.0 * ok / total if total else 0:.1f} % within "
             f"{metric} <= {sweep.yield_max:g}"]
    for k, v in run_info.items():
        lines.append(f"{k}: {v}")
    vals = [m for r in rows if (m := _metric(r, metric)) is not None]
    if vals:
        lines.append(f"{metric}: min {min(vals):g}, median {sorted(vals)[len(vals) // 2]:g}, max {max(vals):g}")
        counts: dict = {}
        for v in vals:
            b = math.ceil(v) if isinstance(v, float) else v
            counts[b] = counts.get(b, 0) + 1
        lines.append(f"{metric} (rounded up) histogram: " + ", ".join(f"{k}: {counts[k]}" for k in sorted(counts)))
    sens = sensitivity(sweep, rows)
    if sens:
        lines.append("")
        lines.append("what limits it: correlation of each swept number with the metrics over the completed cases "
                     "(Pearson r; |r| largest first)")
        for key, r_dwell, r_truth in sens:
            lines.append(f"  {key:48s} {metric} r {_r(r_dwell)}   truth_max_counts r {_r(r_truth)}")
    lines.append("")
    lines.append(f"worst {min(n_worst, total)} cases:")
    by_index = {c["index"]: c for c in sweep.cases}
    for r in worst(rows, metric, n_worst):
        vals_s = ", ".join(f"{p.key}={_fmt(r.get(p.key))}" for p in sweep.params)
        if r.get("status") != "ok":
            what = f"{r['status'].upper()}: {r.get('error')}"
        else:
            what = (f"dwell max {r.get('dwell_max_counts')}, truth {_short(r.get('truth_max_counts'))}, "
                    f"peak torque {_short(r.get('peak_torque_nm'))} N*m, clamp {_short(r.get('torque_clamp_ms'))} ms, "
                    f"faults {r.get('faults_latched') or '-'}")
        lines.append(f"  {r['case']} (seed {r['seed']}) {vals_s}: {what}")
        lines.append(f"    {rerun_command(sweep, by_index[r['index']])}")
    return "\n".join(lines) + "\n"


def sensitivity(sweep, rows: list[dict]) -> list[tuple[str, float | None, float | None]]:
    """(parameter, r with the yield metric, r with the true punch error), by |r| with the true error."""
    ok = [r for r in rows if r.get("status") == "ok"]
    out = []
    for p in sweep.params:
        xs = [r.get(p.key) for r in ok]
        if len(ok) < 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
            continue
        x = np.asarray(xs, float)
        if np.ptp(x) == 0:
            continue

        def corr(col):
            y = np.asarray([r.get(col) if r.get(col) is not None else np.nan for r in ok], float)
            m = np.isfinite(y)
            if m.sum() < 3 or np.ptp(y[m]) == 0:
                return None
            return float(np.corrcoef(x[m], y[m])[0, 1])
        out.append((p.key, corr(sweep.yield_metric), corr("truth_max_counts")))
    return sorted(out, key=lambda t: -abs(t[2] if t[2] is not None else (t[1] or 0.0)))


def _r(v) -> str:
    return "   -" if v is None else f"{v:+.2f}"


def _short(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def plot(sweep, rows: list[dict], path: Path) -> Path:
    # matplotlib takes 1-2 s to import: only when a report is drawn
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = sweep.yield_metric
    numeric = [p for p in sweep.params if p.key != "faults" and all(isinstance(r.get(p.key), (int, float))
                                                                     and not isinstance(r.get(p.key), bool)
                                                                     for r in rows)]
    cat = [p for p in sweep.params if p not in numeric]
    grid2 = [p for p in sweep.grid_params if p in numeric and len(p.axis) > 1]
    heat = len(grid2) == 2
    panels = len(numeric) + len(cat) + int(heat) + 1
    cols = min(3, panels)
    nrows = math.ceil(panels / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.0 * cols, 3.8 * nrows), squeeze=False)
    axes = list(axes.ravel())
    good = [r for r in rows if _metric(r, metric) is not None]
    bad = [r for r in rows if _metric(r, metric) is None]
    top = max([_metric(r, metric) for r in good], default=1.0)
    i = 0
    for p in numeric:
        ax = axes[i]
        i += 1
        x = [r[p.key] for r in good]
        y = [_metric(r, metric) for r in good]
        c = ["tab:green" if r.get("within") else "tab:orange" for r in good]
        ax.scatter(x, y, s=12, c=c, alpha=0.7)
        if bad:
            ax.scatter([r[p.key] for r in bad], [top * 1.1 + 0.5] * len(bad), marker="x", c="red", label="failed")
            ax.legend(fontsize=7)
        ax.axhline(sweep.yield_max, color="grey", lw=0.8, ls="--")
        ax.set_xlabel(p.key, fontsize=8)
        ax.set_ylabel(metric)
        if top > 20:
            ax.set_yscale("symlog", linthresh=2.0)
    for p in cat:
        ax = axes[i]
        i += 1
        labels = [str(v) for v in (p.axis or sorted({str(r.get(p.key)) for r in rows}))]
        for j, lab in enumerate(labels):
            ys = [_metric(r, metric) for r in good if str(r.get(p.key)) == lab]
            ax.scatter([j] * len(ys), ys, s=12, alpha=0.7)
            nb = sum(1 for r in bad if str(r.get(p.key)) == lab)
            if nb:
                ax.scatter([j], [top * 1.1 + 0.5], marker="x", c="red")
        ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=7)
        ax.axhline(sweep.yield_max, color="grey", lw=0.8, ls="--")
        ax.set_xlabel(p.key, fontsize=8)
        ax.set_ylabel(metric)
        if top > 20:
            ax.set_yscale("symlog", linthresh=2.0)
    if heat:
        ax = axes[i]
        i += 1
        px, py = grid2
        m = np.full((len(py.axis), len(px.axis)), np.nan)
        for r in rows:
            jx, jy = px.axis.index(r[px.key]), py.axis.index(r[py.key])
            v = _metric(r, metric)
            v = np.inf if v is None else v
            m[jy, jx] = v if np.isnan(m[jy, jx]) else max(m[jy, jx], v)
        shown = np.where(np.isinf(m), np.nan, m)
        im = ax.imshow(shown, origin="lower", aspect="auto", cmap="viridis_r")
        for jy in range(m.shape[0]):
            for jx in range(m.shape[1]):
                v = m[jy, jx]
                light = np.isfinite(v) and im.norm(v) > 0.5      # viridis_r: high values are dark
                ax.text(jx, jy, "fail" if np.isinf(v) else ("" if np.isnan(v) else f"{v:.3g}"), ha="center",
                        va="center", fontsize=7, color="w" if light or np.isinf(v) else "k")
        ax.set_xticks(range(len(px.axis)), [f"{v:g}" for v in px.axis], fontsize=7)
        ax.set_yticks(range(len(py.axis)), [f"{v:g}" for v in py.axis], fontsize=7)
        ax.set_xlabel(px.key, fontsize=8)
        ax.set_ylabel(py.key, fontsize=8)
        ax.set_title(f"worst {metric} per cell", fontsize=9)
        fig.colorbar(im, ax=ax)
    ax = axes[i]
    i += 1
    vals = [_metric(r, metric) for r in good]
    if vals:
        ax.hist(vals, bins=min(30, max(5, len(set(vals)))), color="tab:blue")
    ax.axvline(sweep.yield_max, color="grey", lw=0.8, ls="--")
    ax.set_xlabel(metric)
    ax.set_ylabel("cases")
    ok, total = yield_of(rows)
    ax.set_title(f"yield {ok}/{total} = {100.0 * ok / max(total, 1):.1f} %", fontsize=9)
    for ax in axes[i:]:
        ax.axis("off")
    fig.suptitle(f"sweep {sweep.name}: {total} cases, {sweep.cycles} cycles each, seed {sweep.seed}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
