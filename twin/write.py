"""The calibrated twin on disk: a model folder in Menagerie shape and a configuration fragment.

:func:`write_model_folder` copies the source assembly's folder
(``<assembly>.xml``, ``scene.xml``, ``LICENSE``, ``CHANGELOG.md``, assets)
and writes the fitted model parameters into the MJCF attributes they come
from, in the file's own text (its layout and comments kept; by element name, the scenario-event naming: ``tendon.spring_*.stiffness``
is the ``stiffness`` of every ``spatial`` tendon matching ``spring_*``; LuGre
parameters are slots of the actuator's ``lugre``; a body's mass scales its own
geoms' ``mass``). The written file is compiled and every fitted value read
back from the compiled model: a value that did not land is an error, never a
silently wrong twin. The README states the fitted values, their 95 %
intervals, which are not identifiable and the logs they came from (by name
and SHA-256); the CHANGELOG gains an entry.

:func:`write_fragment` writes the drive and sensor values as a TOML fragment
(``[rig]`` with ``model`` pointing at the folder's ``scene.xml``,
``[rig.drive_params]``, ``[rig.sensors.*]``) to put over a test's
configuration; :func:`fragment_overrides` reads it back as ``--set`` strings.
"""
from __future__ import annotations

import datetime
import fnmatch
import math
import pathlib
import re
import shutil
import tomllib
import xml.etree.ElementTree as ET

import mujoco

from rig.sim.events import model_value

__all__ = ["write_model_folder", "write_fragment", "fragment_overrides", "WriteError"]

_LUGRE_SLOT = {"lugre_stiffness": 0, "lugre_damping": 1, "lugre_coulomb": 2, "lugre_static": 3, "lugre_stribeck": 4}


class WriteError(ValueError):
    """A fitted value that cannot be written into the MJCF (or did not land); the message names it."""


def _num(v: float) -> str:
    return repr(float(v))


def _named(root: ET.Element, kind: str, pattern: str) -> list[ET.Element]:
    """The elements of ``kind`` (joint, tendon, actuator, body) whose name matches ``pattern``."""
    if kind == "tendon":
        pool = [e for t in root.iter("tendon") for e in t]
    elif kind == "actuator":
        pool = [e for a in root.iter("actuator") for e in a]
    else:
        pool = list(root.iter(kind))
    return [e for e in pool if fnmatch.fnmatchcase(e.get("name", ""), pattern)]


def _set_one(e: ET.Element, kind: str, param: str, value: float, name: str, touched: list) -> str:
    """Write ``value`` into element ``e`` (its attributes; ``touched`` collects ``(element, attribute)``);
    returns a note of what changed."""
    if kind in ("joint", "tendon") or (kind == "actuator" and param in ("damping", "resistance")):
        old = e.get(param, "")
        e.set(param, _num(value))
        touched.append((e, param))
        return f"{e.tag} '{e.get('name')}' {param}: {old or '(default)'} -> {_num(value)}"
    if kind == "actuator" and param in _LUGRE_SLOT:
        vals = [float(v) for v in e.get("lugre", "0 0 0 0 0").split()]
        old = vals[_LUGRE_SLOT[param]]
        vals[_LUGRE_SLOT[param]] = float(value)
        e.set("lugre", " ".join(_num(v) for v in vals))
        touched.append((e, "lugre"))
        return f"{e.tag} '{e.get('name')}' lugre[{param.removeprefix('lugre_')}]: {old!r} -> {_num(value)}"
    if kind == "actuator" and param == "motor_constant":
        vals = [float(v) for v in e.get("motorconst", "0 0").split()]
        pos = [v for v in vals if v > 0]
        k_old = math.sqrt(vals[0] * vals[1]) if len(pos) == 2 else (pos[0] if pos else 0.0)
        if not k_old > 0:
            raise WriteError(f"{name}: actuator '{e.get('name')}' has no motorconst to scale")
        e.set("motorconst", " ".join(_num(v * value / k_old) for v in vals))
        touched.append((e, "motorconst"))
        return f"{e.tag} '{e.get('name')}' motorconst: K {k_old!r} -> {_num(value)}"
    if kind == "actuator" and param == "gain":
        attr = "kp" if e.tag == "position" else None
        if attr:
            old = e.get(attr, "")
            e.set(attr, _num(value))
            touched.append((e, attr))
            return f"{e.tag} '{e.get('name')}' kp: {old} -> {_num(value)}"
        vals = (e.get("gainprm") or "1").split()
        old = vals[0]
        vals[0] = _num(value)
        e.set("gainprm", " ".join(vals))
        touched.append((e, "gainprm"))
        return f"{e.tag} '{e.get('name')}' gainprm[0]: {old} -> {_num(value)}"
    if kind == "body" and param == "mass":
        inertial = e.find("inertial")
        if inertial is not None and inertial.get("mass"):
            old = inertial.get("mass")
            inertial.set("mass", _num(value))
            touched.append((inertial, "mass"))
            return f"body '{e.get('name')}' inertial mass: {old} -> {_num(value)}"
        geoms = e.findall("geom")
        if not geoms or any(g.get("mass") is None for g in geoms):
            raise WriteError(f"{name}: body '{e.get('name')}' takes its mass from geom densities; "
                             "give its geoms a mass (or the body an inertial) to write a fitted mass")
        total = sum(float(g.get("mass")) for g in geoms)
        for g in geoms:
            if not g.get("name"):
                raise WriteError(f"{name}: body '{e.get('name')}' has an unnamed geom; name its geoms to write a mass")
            g.set("mass", _num(float(g.get("mass")) * value / total))
            touched.append((g, "mass"))
        return (f"body '{e.get('name')}' mass {total!r} -> {_num(value)} (its geoms' masses scaled by "
                f"{value / total:.6g})")
    raise WriteError(f"{name}: cannot write a fitted '{param}' of a {kind} into the MJCF")


def _start_tag(text: str, tag: str, name: str) -> re.Match:
    """The start tag ``<tag ... name="name" ...>`` in ``text`` (attributes may span lines)."""
    m = re.search(rf'<{tag}\b[^>]*?\bname="{re.escape(name)}"[^>]*>', text)
    if m is None:
        raise WriteError(f"cannot find <{tag} name=\"{name}\"> in the MJCF text")
    return m


def _set_attr(tag_text: str, attr: str, value: str) -> str:
    """``tag_text`` (one start tag) with ``attr="value"``, replaced in place or added before its end."""
    pat = re.compile(rf'(\s){attr}="[^"]*"')
    if pat.search(tag_text):
        return pat.sub(lambda m: f'{m.group(1)}{attr}="{value}"', tag_text, count=1)
    end = len(tag_text) - (2 if tag_text.endswith("/>") else 1)
    return f'{tag_text[:end].rstrip()} {attr}="{value}"{tag_text[end:]}'


def _edit_text(text: str, touched: list, parents: dict) -> str:
    """Write the touched attributes into the original text, element by element (its layout and comments kept)."""
    for e, attr in touched:
        if e.get("name"):
            m = _start_tag(text, e.tag, e.get("name"))
        else:                                   # an unnamed inertial: the first one inside its named body
            body = parents[e]
            b = _start_tag(text, body.tag, body.get("name"))
            m = re.compile(rf"<{e.tag}\b[^>]*>").search(text, b.end())
            if m is None or "<body" in text[b.end():m.start()]:
                raise WriteError(f"cannot find the <{e.tag}> of body '{body.get('name')}' in the MJCF text")
        text = text[:m.start()] + _set_attr(m.group(0), attr, e.get(attr)) + text[m.end():]
    return text


def write_model_folder(source_scene: str | pathlib.Path, out_dir: str | pathlib.Path, values: dict[str, float],
                       readme: str, changelog_entry: str) -> pathlib.Path:
    """Copy the assembly of ``source_scene`` into ``out_dir/<assembly>/`` with the model ``values`` written in.

    Parameters
    ----------
    source_scene : the source model's ``scene.xml`` (it includes ``<assembly>.xml``).
    out_dir : where the folder goes (an existing folder of the same name is replaced).
    values : model parameter name (``kind.name.param``) -> fitted value (SI).
    readme : the README's text.
    changelog_entry : Markdown lines added at the top of the CHANGELOG.

    Returns
    -------
    The path of the written ``scene.xml``.

    Raises
    ------
    WriteError
        A value cannot be written, or the compiled model does not hold it.
    """
    src = pathlib.Path(source_scene).resolve()
    folder = src.parent
    assembly = folder / f"{folder.name}.xml"
    if not assembly.is_file():
        raise WriteError(f"--model: {folder} is not in Menagerie shape (no {assembly.name} beside {src.name})")
    dst = pathlib.Path(out_dir) / folder.name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(folder, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    text = assembly.read_text()
    root = ET.fromstring(text, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    notes, touched = [], []
    for name, value in values.items():
        kind, pattern, param = name.split(".")
        hits = _named(root, kind, pattern)
        if not hits:
            raise WriteError(f"{name}: no {kind} named '{pattern}' in {assembly.name}")
        for e in hits:
            notes.append(_set_one(e, kind, param, value, name, touched))
    parents = {c: p for p in root.iter() for c in p}
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    banner = ("<!--\n  CALIBRATED copy of models_mjcf/" + folder.name + f" (rig calibrate, {stamp}); README.md gives\n"
              "  the fitted values with their 95 % intervals and the logs they came from. Changed here:\n"
              + "".join(f"    {n}\n" for n in notes) + "-->\n")
    (dst / assembly.name).write_text(banner + _edit_text(text, touched, parents))
    (dst / "README.md").write_text(readme)
    old_log = (dst / "CHANGELOG.md").read_text() if (dst / "CHANGELOG.md").exists() else "# Changelog\n"
    lines = old_log.splitlines()
    at = next((i + 1 for i, ln in enumerate(lines) if ln.startswith("# ")), 0)
    lines[at:at] = ["", changelog_entry.rstrip()]
    (dst / "CHANGELOG.md").write_text("\n".join(lines) + "\n")
    scene = dst / src.name
    try:
        model = mujoco.MjModel.from_xml_path(str(scene))
    except Exception as e:          # noqa: BLE001 - MuJoCo's message, on one line
        raise WriteError(f"the written twin {scene} does not compile: {' '.join(str(e).split())}") from None
    for name, value in values.items():
        got = model_value(model, name, "twin")
        if not math.isclose(got, value, rel_tol=1e-9, abs_tol=1e-15):
            raise WriteError(f"{name}: wrote {value!r}, the compiled twin holds {got!r}")
    return scene


def write_fragment(path: str | pathlib.Path, scene: str | pathlib.Path, drive: dict[str, tuple[float, float, str]],
                   sensors: dict[str, dict[str, tuple[float, str]]], header: str) -> pathlib.Path:
    """The configuration fragment of the twin (TOML; a comment after each fitted value gives its interval).

    Parameters
    ----------
    path : the file to write.
    scene : the twin's ``scene.xml`` (``rig.model``; written as an absolute path).
    drive : ``{key: (value, ci_half_width, unit)}`` of ``[rig.drive_params]``.
    sensors : ``{"force"|"position": {key: (value, note)}}`` of ``[rig.sensors.*]``.
    header : comment lines at the top (without ``#``).
    """
    out = [f"# {ln}" if ln else "#" for ln in header.splitlines()]
    out += ["", "[rig]", f'model = "{pathlib.Path(scene).resolve().as_posix()}"']
    if drive:
        out += ["", "[rig.drive_params]"]
        for k, (v, ci, unit) in drive.items():
            out.append(f"{k} = {_num(v)}    # {unit}, 95 % interval +/- {ci:.3g}")
    for ch, keys in sensors.items():
        if keys:
            out += ["", f"[rig.sensors.{ch}]"]
            for k, (v, note) in keys.items():
                out.append(f"{k} = {_num(v)}" + (f"    # {note}" if note else ""))
    p = pathlib.Path(path)
    p.write_text("\n".join(out) + "\n")
    tomllib.loads(p.read_text())           # it reads back
    return p


def fragment_overrides(path: str | pathlib.Path) -> list[str]:
    """A fragment as ``KEY=VALUE`` overrides for :func:`testconfig.load_config`."""
    data = tomllib.loads(pathlib.Path(path).read_text())
    out = []

    def walk(prefix, d):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            elif isinstance(v, str):
                out.append(f'{prefix}{k}="{v}"')
            else:
                out.append(f"{prefix}{k}={v!r}")
    walk("", data)
    return out
