"""The calibration's report: Markdown and PNG figures.

* ``fit_<log>.png`` - per log: measured position and force with the start model's and the
  calibrated twin's predictions over them, and the residuals (in the fit's band) of both;
* ``correlation.png`` - the correlation matrix of the fitted parameters;
* ``parameters.png`` - each fitted value over its start, with its 95 % interval (and the truth,
  when a study knows it);
* ``report.md`` - the logs, the values with their intervals, what is not identifiable and why,
  the correlations, the collinear directions of the Jacobian, the residuals before and after.

The figures use matplotlib's Agg canvas (headless).
"""
from __future__ import annotations

import math
import pathlib

import numpy as np
from scipy.signal import butter, sosfiltfilt

__all__ = ["write_report", "fmt", "parameter_rows", "collinear_directions", "per_log_intervals"]

#: a Jacobian direction with a collinearity index above this is reported (Brun et al. 2001 use 10-15)
GAMMA_REPORT = 10.0


def fmt(v: float, digits: int = 5) -> str:
    """A number for a table: ``g`` format, inf and NaN spelled out."""
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.{digits}g}"


def _rel(path) -> str:
    """A path relative to the working directory when it lies below it."""
    p = pathlib.Path(path).resolve()
    try:
        return str(p.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return str(p)


def _short(name: str) -> str:
    return name.replace("actuator.guide_friction.", "friction.").replace("tendon.spring_*.", "springs.")


def collinear_directions(cal, gamma_min: float = GAMMA_REPORT) -> list[tuple[float, list[tuple[str, float]]]]:
    """Near-collinear directions of the Jacobian: ``(collinearity index, [(parameter, weight), ...])``.

    The columns of the weighted Jacobian scaled to unit length; an eigenvalue ``l`` of their Gram
    matrix gives the index ``1 / sqrt(l)`` (how much a unit change of the residual along the
    direction needs of the parameters); the parameters that carry the eigenvector are listed.
    """
    J = cal.jacobian
    if J is None or J.size == 0:
        return []
    norms = np.linalg.norm(J, axis=0)
    ok = norms > 0
    S = J[:, ok] / norms[ok]
    names = [n for n, k in zip(cal.corr_names, ok) if k]
    lam, V = np.linalg.eigh(S.T @ S)
    out = []
    for lm, v in zip(lam, V.T):
        g = 1.0 / math.sqrt(max(lm, 1e-300))
        if g >= gamma_min:
            members = [(names[i], float(v[i])) for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.2]
            out.append((g, members))
    return out


def per_log_intervals(cal) -> dict[str, dict[str, float]]:
    """Each log's own relative 95 % interval of every parameter (all parameters fitted, only its rows used).

    From the Jacobian and residual at the optimum (no new simulation): which excitation identifies
    what. ``inf`` where a log alone does not determine a parameter. Keys: log names and ``"all"``.
    """
    from twin.fit import _covariance
    J, r = cal.jacobian, cal.residual
    if J is None or r is None or not cal.segments:
        return {}
    bounds = np.cumsum([0] + list(cal.segments))
    per = len(cal.segments) // max(1, len(cal.logs))          # segments per log (its channels)
    block = cal.block
    out = {}
    sets = {lg.name: range(i * per, (i + 1) * per) for i, lg in enumerate(cal.logs)}
    sets["all"] = range(len(cal.segments))
    for name, segs in sets.items():
        rows = np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in segs])
        _, C = _covariance(J[rows], cal.s2, r[rows], [cal.segments[k] for k in segs], block)
        rel = {}
        for j, pname in enumerate(cal.corr_names):
            spec = next(sp for sp in cal.specs if sp.name == pname)
            sd = math.sqrt(C[j, j]) if np.isfinite(C[j, j]) and C[j, j] >= 0 else math.inf
            x = spec.to_x(cal.values[pname])
            if spec.mode == "additive":
                rel[pname] = 1.96 * sd                       # in units of the offset's scale
            elif spec.mode == "samples":
                rel[pname] = 1.96 * sd                       # in samples
            elif spec.mode == "tau":
                rel[pname] = 1.96 * sd / x if x > 0 else math.inf
            else:
                rel[pname] = 1.96 * sd / abs(x) if x else math.inf
        out[name] = rel
    return out


def parameter_rows(cal, truth: dict | None = None) -> list[dict]:
    """One row per fitted parameter (SI), with the truth and the error when ``truth`` is given."""
    rows = []
    for s in cal.specs:
        v = cal.values[s.name]
        lo, hi = cal.interval[s.name]
        row = {"name": s.name, "unit": s.unit, "start": s.start, "value": v, "ci": cal.ci[s.name],
               "ci_jacobian": cal.ci_jacobian[s.name], "lo": lo, "hi": hi, "identifiable": cal.identifiable[s.name], "reason": cal.reason[s.name]}
        if truth is not None and s.name in truth:
            tv = truth[s.name]
            row["truth"] = tv
            row["error_pct"] = 100.0 * (v / tv - 1.0) if tv else math.nan
            row["within_ci"] = lo - 1e-15 <= tv <= hi + 1e-15
        rows.append(row)
    return rows


def _plot_log(cal, lg, path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tr = cal.traces[lg.name]
    t = np.arange(lg.n) * lg.dt
    fc = min(cal.options.cutoff_hz, 0.45 / lg.dt)
    sos = butter(4, fc * 2 * lg.dt, output="sos")
    fig = Figure(figsize=(10, 7.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2, sharex=True)
    v = lg.valid
    st = max(1, lg.n // 6000)                # a trace of at most ~6000 points: the figure, not the data
    t = t[::st]
    for col, (meas, key, unit, scale, label) in enumerate(((lg.y, "y", "mm", 1e3, "position y_exp"),
                                                         (lg.f, "f", "N", 1.0, "force"))):
        a = ax[0, col]
        vs = v[::st]
        a.plot(t[vs], meas[::st][vs] * scale, color="0.55", lw=0.8, label="logged")
        a.plot(t, tr[f"{key}_start"][::st] * scale, color="C3", lw=0.8, alpha=0.8, label="start model")
        a.plot(t, tr[f"{key}_final"][::st] * scale, color="C0", lw=0.8, ls="--", label="calibrated twin")
        a.set_ylabel(f"{label} [{unit}]")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
        b = ax[1, col]
        for which, color, lab in (("start", "C3", "start model"), ("final", "C0", "calibrated twin")):
            e = np.where(v, meas - tr[f"{key}_{which}"], 0.0)
            rms = cal.rms[lg.name]["position" if key == "y" else "force"][which]
            b.plot(t, sosfiltfilt(sos, e)[::st] * scale, color=color, lw=0.8,
                   label=f"{lab}: rms {rms * scale:.3g} {unit} (band < {fc:.0f} Hz)")
        b.set_ylabel(f"residual, logged - model [{unit}]")
        b.set_xlabel("rig time [s]")
        b.grid(True, alpha=0.3)
        b.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{lg.name} ({lg.signal or 'log'}): before and after calibration", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _plot_corr(cal, path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(cal.corr_names)
    fig = Figure(figsize=(1.2 + 0.55 * n, 0.9 + 0.5 * n))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    c = np.nan_to_num(cal.corr, nan=0.0)
    im = ax.imshow(c, vmin=-1, vmax=1, cmap="RdBu_r")
    labels = [_short(s) for s in cal.corr_names]
    ax.set_xticks(range(n), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(n), labels, fontsize=7)
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{c[i, j]:.2f}", ha="center", va="center", fontsize=5.5,
                    color="white" if abs(c[i, j]) > 0.6 else "black")
    fig.colorbar(im, ax=ax, shrink=0.8, label="correlation")
    ax.set_title("Correlation of the fitted parameters (at the optimum)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _plot_params(cal, path: pathlib.Path, truth: dict | None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    specs = [s for s in cal.specs if s.start != 0]
    n = len(specs)
    fig = Figure(figsize=(8, 0.9 + 0.36 * n))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    y = np.arange(n)[::-1]
    ratios = [cal.values[s.name] / s.start for s in specs] + [truth[s.name] / s.start for s in specs
                                                             if truth is not None and s.name in truth]
    xmax = float(min(5.0, max(2.0, 1.15 * max(ratios))))
    xmin = float(max(-5.0, min(0.0, 1.15 * min(ratios))))
    for yi, s in zip(y, specs):
        v = cal.values[s.name] / s.start
        lo, hi = (np.array(cal.interval[s.name]) / s.start)
        ok = cal.identifiable[s.name]
        color = "C0" if ok else "C1"
        lo_c, hi_c = max(min(lo, hi), xmin), min(max(lo, hi), xmax)
        ax.plot([lo_c, hi_c], [yi, yi], color=color, lw=3, alpha=0.5)
        ax.plot(v, yi, "o", color=color, ms=5)
        if truth is not None and s.name in truth:
            ax.plot(truth[s.name] / s.start, yi, "kx", ms=7)
    ax.axvline(1.0, color="0.6", ls=":", lw=1)
    ax.set_yticks(y, [_short(s.name) for s in specs], fontsize=7)
    ax.set_xlabel("value / start value (bar: 95 % interval; orange: not identifiable" +
                  ("; x: truth)" if truth else ")"))
    ax.set_xlim(xmin, xmax)
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_report(cal, out_dir: str | pathlib.Path, title: str = "Calibration", truth: dict | None = None,
                 extra: list[str] | None = None, twin: dict | None = None) -> pathlib.Path:
    """``report.md`` and its figures in ``out_dir``; returns the Markdown's path.

    ``truth`` (name -> value) adds the true values and the errors (a study on a rig whose truth is
    known); ``extra`` are Markdown lines added at the end; ``twin`` names the written files
    (``{"scene": ..., "fragment": ...}``).
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = []
    for lg in cal.logs:
        p = out / f"fit_{lg.name}.png"
        _plot_log(cal, lg, p)
        figs.append(p)
    if len(cal.corr_names) > 1:
        _plot_corr(cal, out / "correlation.png")
    _plot_params(cal, out / "parameters.png", truth)
    L = [f"# {title}", ""]
    L += [f"{len(cal.logs)} log(s), {len(cal.specs)} parameters, {cal.nfev} simulations of the logs, "
          f"{cal.rounds} round(s), {cal.wall_s:.1f} s. Residual band: below {cal.options.cutoff_hz:g} Hz; "
          f"s^2 = {cal.s2:.3g} over {cal.n_residual} weighted residual samples. How the fit works and what each "
          "excitation identifies: [docs/calibration.md](../../docs/calibration.md).", ""]
    if twin:
        L += [f"The twin: `{_rel(twin.get('scene'))}` (a model folder in Menagerie shape) and the configuration "
              f"fragment `{_rel(twin.get('fragment'))}`.", ""]
    L += ["## Logs", "", "| log | signal | duration [s] | ticks compared | SHA-256 |", "|---|---|---|---|---|"]
    for lg in cal.logs:
        L.append(f"| `{lg.name}` | {lg.signal or '-'} | {lg.duration_s:.2f} | {int(lg.valid.sum())} | "
                 f"`{lg.sha256[:16]}` |")
    L += ["", "## Fitted parameters", ""]
    rows = parameter_rows(cal, truth)
    L += ["The 95 % interval is the block-robust one (never narrower than the Jacobian's); the Jacobian's own "
          "half-width, from s^2 (J^T J)^-1, is the column beside it.", ""]
    if truth is not None:
        L += ["| parameter | unit | start | true | fitted | 95 % interval | Jacobian's +/- | error | truth in interval "
              "| identifiable |", "|---|---|---|---|---|---|---|---|---|---|"]
    else:
        L += ["| parameter | unit | start | fitted | 95 % interval | Jacobian's +/- | identifiable |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        ident = "yes" if r["identifiable"] else f"**no**: {r['reason']}"
        if r["identifiable"] and r["reason"]:
            ident = f"yes ({r['reason']})"
        iv = f"[{fmt(r['lo'])}, {fmt(r['hi'])}]"
        if truth is not None:
            err = f"{r['error_pct']:+.2f} %" if "error_pct" in r and math.isfinite(r["error_pct"]) else "-"
            inside = ("yes" if r.get("within_ci") else "no") if "truth" in r else "-"
            L.append(f"| `{r['name']}` | {r['unit']} | {fmt(r['start'])} | {fmt(r.get('truth'))} | "
                     f"{fmt(r['value'])} | {iv} | {fmt(r['ci_jacobian'], 3)} | {err} | {inside} | {ident} |")
        else:
            L.append(f"| `{r['name']}` | {r['unit']} | {fmt(r['start'])} | {fmt(r['value'])} | {iv} | "
                     f"{fmt(r['ci_jacobian'], 3)} | {ident} |")
    L += ["", "![parameters](parameters.png)", ""]
    if cal.derived:
        L += ["### Derived: the spring law f = k x + k3 x^3 (Eq. 16, least squares over +/-25 mm)", "",
              "| quantity | unit | start | fitted | 95 % interval |" + (" true |" if truth else ""),
              "|---|---|---|---|---|" + ("---|" if truth else "")]
        for name, d in cal.derived.items():
            line = (f"| `{name}` | {d['unit']} | {fmt(d['start'])} | {fmt(d['value'])} | "
                    f"+/- {fmt(d['ci'], 3)} |")
            if truth:
                line += f" {fmt(truth.get(name))} |"
            L.append(line)
        L.append("")
    bad = [r for r in rows if not r["identifiable"]]
    L += ["## Not identifiable from these logs", ""]
    if bad:
        L += [f"* `{r['name']}`: {r['reason']}" for r in bad]
    else:
        L.append("Every fitted parameter is identified (95 % interval within "
                 f"{100 * cal.options.rel_ci_max:.0f} % of its value; a delay to the sample).")
    dirs = collinear_directions(cal)
    if dirs:
        L += ["", "Near-collinear directions of the Jacobian (collinearity index = 1/sqrt of the eigenvalue of "
              "the normalized sensitivities' Gram matrix; above ~10 the parameters are identified together, "
              "not apart):", ""]
        for g, members in dirs:
            L.append(f"* index {g:.0f}: " + ", ".join(f"`{n}` ({w:+.2f})" for n, w in members))
    hi_corr = [(abs(cal.corr[i, j]), cal.corr_names[i], cal.corr_names[j]) for i in range(len(cal.corr_names))
               for j in range(i) if np.isfinite(cal.corr[i, j]) and abs(cal.corr[i, j]) > 0.9]
    if hi_corr:
        L += ["", "Correlations above 0.9: " + "; ".join(f"`{a}` and `{b}` {c:.3f}" for c, a, b in sorted(hi_corr,
                                                                                                 reverse=True))]
    per = per_log_intervals(cal)
    if per and len(cal.logs) > 1:
        names = [lg.name for lg in cal.logs] + ["all"]
        L += ["", "## Which log identifies what", "",
              "The 95 % interval of each parameter from one log's residual alone (every parameter still fitted; "
              "the Jacobian and residual at the optimum, no new fit), relative to the value; a delay's in "
              "samples, an offset's in its unit. `-` marks a log that does not determine the parameter "
              "(above 100 %).", "",
              "| parameter | " + " | ".join(f"`{n}`" for n in names) + " |", "|---|" + "---|" * len(names)]

        def cell(v, spec):
            if not math.isfinite(v) or (spec.mode in ("relative", "tau") and v > 1.0):
                return "-"
            if spec.mode == "samples":
                return f"{v:.2g} samples"
            if spec.mode == "additive":
                return f"{v * spec.scale:.2g} {spec.unit}"
            return f"{100 * v:.2g} %"

        for s in cal.specs:
            L.append(f"| `{s.name}` | " + " | ".join(cell(per[n].get(s.name, math.inf), s) for n in names) + " |")
    L += ["", "![correlation](correlation.png)", "", "## Residuals (logged - model, in the band), rms", "",
          "| log | position, start | position, twin | force, start | force, twin |", "|---|---|---|---|---|"]
    for lg in cal.logs:
        r = cal.rms[lg.name]
        L.append(f"| `{lg.name}` | {r['position']['start'] * 1e6:.3g} um | {r['position']['final'] * 1e6:.3g} um | "
                 f"{r['force']['start']:.3g} N | {r['force']['final']:.3g} N |")
    L.append("")
    for p in figs:
        L += [f"![{p.stem}]({p.name})", ""]
    L += extra or []
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path
