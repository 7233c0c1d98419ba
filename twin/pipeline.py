"""From logs to a twin: read and check the logs, choose the start and the parameters, fit, write it all.

:func:`calibrate_logs` is what ``rig calibrate`` runs: the logs
(:func:`twin.logs.read_ident_log`), the rig to start from (``--config``
and ``--set``, else the first log's own configuration; ``--model``
replaces its model), the parameters (``--params`` names or a TOML file,
else :data:`twin.params.DEFAULT_PARAMS`), the fit (:func:`twin.fit.calibrate`),
then the twin's model folder and configuration fragment (:mod:`twin.write`)
and the report (:mod:`twin.report`).

Every problem found before the fit is a :class:`CalibrationError`, one line
naming the offending file, key or value.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
import pathlib
import tomllib
from dataclasses import dataclass

from models_mjcf import model_path
from rig.sim.rig import load_model, mjcf_files
from testconfig import ConfigError, TestConfig, load_config, replace
from twin.fit import Calibration, FitOptions, calibrate
from twin.logs import IdentLog, LogError, mjcf_model_names, read_ident_log
from twin.params import DEFAULT_PARAMS, ParamError, resolve_params
from twin.report import fmt, parameter_rows, write_report
from twin.write import WriteError, write_fragment, write_model_folder

__all__ = ["CalibrationError", "CalibrationOutput", "calibrate_logs", "read_params_file", "start_config"]


class CalibrationError(ValueError):
    """Bad input to a calibration; the message is one line naming the offending file, key or value."""


@dataclass
class CalibrationOutput:
    """What :func:`calibrate_logs` fitted and wrote."""

    calibration: Calibration
    config: TestConfig          # the start
    scene: pathlib.Path         # the twin's scene.xml
    fragment: pathlib.Path      # the twin's configuration fragment
    report: pathlib.Path        # report.md
    summary: pathlib.Path       # calibration.json


def read_params_file(path: str | pathlib.Path) -> tuple[list[str], dict[str, tuple[float, float]]]:
    """``[calibrate] params = [...]`` and ``[calibrate.bounds] "name" = [lo, hi]`` of a TOML file."""
    p = pathlib.Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise CalibrationError(f"--params {p}: {e}") from None
    table = data.get("calibrate")
    if not isinstance(table, dict) or "params" not in table:
        raise CalibrationError(f"--params {p}: needs a [calibrate] table with params = [...]")
    unknown = sorted(set(table) - {"params", "bounds"})
    if unknown:
        raise CalibrationError(f"--params {p}: unknown key 'calibrate.{unknown[0]}' (known: params, bounds)")
    names = table["params"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CalibrationError(f"--params {p}: calibrate.params must be a list of names, got {names!r}")
    bounds = {}
    for k, v in (table.get("bounds") or {}).items():
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v) and v[0] < v[1]):
            raise CalibrationError(f"--params {p}: calibrate.bounds.\"{k}\" must be [low, high], got {v!r}")
        bounds[k] = (float(v[0]), float(v[1]))
    return names, bounds


def _parse_params(params) -> tuple[list[str], dict]:
    if params is None:
        return list(DEFAULT_PARAMS), {}
    if isinstance(params, (list, tuple)):
        return list(params), {}
    text = str(params)
    if text.endswith(".toml"):
        return read_params_file(text)
    return [n.strip() for n in text.split(",") if n.strip()], {}


def start_config(logs: list[IdentLog], config: str | None, overrides, model: str | None) -> TestConfig:
    """The rig to start from: ``config`` with ``overrides``, else the first log's; ``model`` replaces rig.model."""
    try:
        if config is not None:
            cfg = load_config(config, list(overrides or ()))
        else:
            if logs[0].config is None:
                raise CalibrationError(f"{logs[0].path}: carries no config.toml; give the rig with --config FILE")
            cfg = replace(logs[0].config, *(overrides or ()))
        if model is not None:
            cfg = replace(cfg, **{"rig.model": str(model)})
        cfg = replace(cfg, **{"rig.kind": "sim", "rig.url": "", "rig.events": []})
    except ConfigError as e:
        raise CalibrationError(str(e)) from None
    return cfg


def _check_models(logs: list[IdentLog], cfg: TestConfig) -> pathlib.Path:
    """The start model's scene; a log recorded on another model is an error naming both."""
    try:
        scene = model_path(cfg.rig.model)
    except ValueError as e:
        raise CalibrationError(f"--model: {e}") from None
    ours = mjcf_model_names(mjcf_files(scene))
    for lg in logs:
        if lg.model_names and not set(lg.model_names) & set(ours):
            raise CalibrationError(f"{lg.path}: recorded on model {', '.join(map(repr, lg.model_names))}, "
                                   f"not {', '.join(map(repr, ours))} (--model {cfg.rig.model})")
        if not lg.model_names and lg.config is not None and lg.config.rig.kind == "sim":
            name = pathlib.Path(lg.config.rig.model).stem
            if name not in ours and pathlib.Path(lg.config.rig.model).parent.name not in ours:
                raise CalibrationError(f"{lg.path}: recorded on model '{lg.config.rig.model}', not "
                                       f"{', '.join(map(repr, ours))} (--model {cfg.rig.model})")
    return scene


def calibrate_logs(log_paths, out_dir: str | pathlib.Path, model: str | None = None, config: str | None = None,
                   overrides=(), params=None, options: FitOptions | None = None, progress=None,
                   truth: dict | None = None, title: str | None = None,
                   extra_report: list[str] | None = None) -> CalibrationOutput:
    """Fit the simulated rig to the logs and write the twin and the report into ``out_dir``.

    Parameters
    ----------
    log_paths : MCAP files (one control period, one model).
    out_dir : the twin's folder ``<out>/<assembly>/``, ``calibrated.toml``, ``report.md``, figures,
        ``calibration.json``.
    model : the models_mjcf assembly or MJCF path to start from (default: the start configuration's).
    config, overrides : the start configuration (default: the first log's own) and ``KEY=VALUE`` strings.
    params : names (list, or a comma-separated string) or a TOML file; default :data:`DEFAULT_PARAMS`.
    options : the fit's settings.
    progress : callable(str), one line per step.
    truth : the true values (a study on a simulated rig); the report then compares.
    title, extra_report : the report's title and extra Markdown lines.

    Raises
    ------
    CalibrationError
        Bad input, one line (the fit has not started).
    """
    say = progress or (lambda s: None)
    if not log_paths:
        raise CalibrationError("give at least one log")
    try:
        logs = [read_ident_log(p) for p in log_paths]
    except LogError as e:
        raise CalibrationError(str(e)) from None
    names = [lg.name for lg in logs]
    if len(set(names)) != len(names):
        raise CalibrationError(f"two logs share the name '{next(n for n in names if names.count(n) > 1)}'")
    dts = sorted({lg.dt for lg in logs})
    if len(dts) > 1:
        raise CalibrationError(f"{logs[-1].path}: control period {logs[-1].dt} s, the first log's is {logs[0].dt} s; "
                               "calibrate logs of one control period together")
    cfg = start_config(logs, config, overrides, model)
    if abs(cfg.run.dt - logs[0].dt) > 1e-9 * logs[0].dt:
        cfg = replace(cfg, **{"run.dt": logs[0].dt})
    scene = _check_models(logs, cfg)
    try:
        _, mj = load_model(cfg.rig.model)
        names_, bounds = _parse_params(params)
        specs = resolve_params(names_, mj, cfg.rig, logs[0].dt, bounds)
    except (ParamError, ValueError) as e:
        raise CalibrationError(str(e)) from None
    say(f"{len(logs)} log(s), {sum(lg.n for lg in logs)} ticks at {logs[0].dt * 1e3:g} ms; "
        f"{len(specs)} parameters from {scene}")
    try:
        cal = calibrate(logs, cfg.rig, specs, options, progress=say)
    except ValueError as e:           # a parameter the simulated rig cannot take
        raise CalibrationError(str(e)) from None
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    model_values = {s.name: cal.values[s.name] for s in specs if s.where == "model"}
    readme = _twin_readme(cal, scene, stamp)
    entry = (f"## calibrated ({stamp})\n\n* `rig calibrate` fitted {len(model_values)} model parameters to "
             + ", ".join(f"`{lg.path.name}`" for lg in logs) + " (README.md, \"Fitted values\").")
    try:
        twin_scene = write_model_folder(scene, out, model_values, readme, entry)
    except WriteError as e:
        raise CalibrationError(str(e)) from None
    drive = {s.name.split(".")[1]: (cal.values[s.name], cal.ci[s.name], s.unit) for s in specs if s.where == "drive"}
    sensors: dict[str, dict] = {"force": {}, "position": {}}
    for s in specs:
        if s.where == "sensor":
            v = cal.values[s.name]
            note = ("whole samples" if s.key == "delay_s" else
                    f"95 % interval [{fmt(cal.interval[s.name][0], 4)}, {fmt(cal.interval[s.name][1], 4)}]")
            if not cal.identifiable[s.name]:
                note += "; not identifiable: " + cal.reason[s.name]
            sensors[s.channel][s.key] = (round(v / logs[0].dt) * logs[0].dt if s.key == "delay_s" else v, note)
    header = (f"The calibrated twin of rig calibrate ({stamp}), fitted to "
              + ", ".join(lg.path.name for lg in logs) + ".\n"
              "Put it over a test's configuration: copy these keys into its [rig] tables, give each as\n"
              "rig run TEST.toml --set KEY=VALUE, or in Python load_config(TEST, fragment_overrides(THIS))\n"
              "(twin.write). Keys not listed keep the test's values.")
    fragment = write_fragment(out / "calibrated.toml", twin_scene, drive, sensors, header)
    extra = list(extra_report or [])
    report = write_report(cal, out, title=title or f"Calibration of {scene.parent.name}", truth=truth,
                          extra=extra, twin={"scene": twin_scene, "fragment": fragment})
    summary = out / "calibration.json"
    summary.write_text(json.dumps(_summary(cal, twin_scene, fragment, truth), indent=2, default=_jsonable))
    return CalibrationOutput(cal, cfg, twin_scene, fragment, report, summary)


def _jsonable(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    return str(o)


def _num(v):
    return v if isinstance(v, float) and math.isfinite(v) else (None if v is None else str(v))


def _summary(cal: Calibration, scene, fragment, truth) -> dict:
    return {
        "logs": [{"path": str(lg.path), "signal": lg.signal, "duration_s": lg.duration_s, "sha256": lg.sha256}
                 for lg in cal.logs],
        "parameters": [{k: (_num(v) if isinstance(v, float) else v) for k, v in r.items()}
                       for r in parameter_rows(cal, truth)],
        "derived": {k: {kk: _num(vv) if isinstance(vv, float) else vv for kk, vv in d.items()}
                    for k, d in cal.derived.items()},
        "rms": cal.rms, "s2": cal.s2, "n_residual": cal.n_residual, "simulations": cal.nfev, "rounds": cal.rounds,
        "wall_s": cal.wall_s, "options": dataclasses.asdict(cal.options),
        "correlation": {"names": cal.corr_names, "matrix": [[_num(float(x)) for x in row] for row in cal.corr]},
        "twin": {"scene": str(scene), "fragment": str(fragment)},
    }


def _twin_readme(cal: Calibration, scene: pathlib.Path, stamp: str) -> str:
    """The twin folder's README: the fitted values with their intervals and logs, then the nominal README."""
    name = scene.parent.name
    rows = parameter_rows(cal)
    L = [f"# {name} (calibrated twin)", "",
         f"A calibrated copy of `models_mjcf/{name}` written by `rig calibrate` on {stamp}. The model files "
         "are the nominal ones with the fitted model parameters written into their attributes (the header of "
         f"`{name}.xml` lists every changed attribute); the fitted drive and sensor values are in the "
         "configuration fragment `calibrated.toml` beside this folder. Every value not listed below is the "
         "nominal model's, with the grades of the nominal README (appended at the end).", "",
         "Grade **[ID]**: identified from the logs below by nonlinear least squares (the logged demand replayed "
         "through this model and its drive, measured position and force compared in the band below "
         f"{cal.options.cutoff_hz:g} Hz; docs/calibration.md). Intervals: 95 %, from the Jacobian at the "
         "optimum: a block-robust sandwich (the residual of a drive on encoder counts is correlated over tens "
         "of milliseconds), never narrower than the Jacobian's own covariance s^2 (J^T J)^-1 "
         f"(s^2 = {cal.s2:.3g}), whose half-width is the last column.", "",
         "## Logs", "", "| log | signal | duration [s] | SHA-256 |", "|---|---|---|---|"]
    for lg in cal.logs:
        L.append(f"| `{lg.path.name}` | {lg.signal or '-'} | {lg.duration_s:.2f} | `{lg.sha256}` |")
    L += ["", "## Fitted values", "",
          "| parameter | unit | nominal | fitted [ID] | 95 % interval | identifiable | Jacobian's +/- |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        ident = "yes" if r["identifiable"] else f"no: {r['reason']}"
        L.append(f"| `{r['name']}` | {r['unit']} | {fmt(r['start'])} | {fmt(r['value'])} | "
                 f"[{fmt(r['lo'])}, {fmt(r['hi'])}] | {ident} | {fmt(r['ci_jacobian'], 3)} |")
    if cal.derived:
        L += ["", "Spring law of Eq. (16), least squares over +/-25 mm (Table 3's form):", ""]
        for k, d in cal.derived.items():
            L.append(f"* `{k}` = {fmt(d['value'])} {d['unit']} (nominal {fmt(d['start'])}; 95 % +/- {fmt(d['ci'], 3)})")
    L += ["", "## Residuals (rms in the band)", "", "| log | position: nominal -> twin | force: nominal -> twin |",
          "|---|---|---|"]
    for lg in cal.logs:
        r = cal.rms[lg.name]
        L.append(f"| `{lg.name}` | {r['position']['start'] * 1e6:.3g} -> {r['position']['final'] * 1e6:.3g} um | "
                 f"{r['force']['start']:.3g} -> {r['force']['final']:.3g} N |")
    nominal = scene.parent / "README.md"
    if nominal.is_file():
        text = nominal.read_text()
        text = "\n".join(("#" + ln) if ln.startswith("#") else ln for ln in text.splitlines())
        L += ["", f"## The nominal model (models_mjcf/{name}/README.md)", "", text]
    return "\n".join(L) + "\n"
