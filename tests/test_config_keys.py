"""The key declarations (flightd.config_keys): one place per key, and everything built from it.

- the committed key reference equals the one generated from the declarations;
- the typed config classes and the planner's and controller's parameters take their defaults
  from the declarations (or the pure core's records), never from a second copy;
- every key, generated from its declaration, refused with a wrong type, out of range, missing
  where required and beside an unknown sibling, each time naming the file and the key path;
- the configuration sits below the daemon: it imports no vehicle, io, scenario or sim code.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

from flightd import config_keys
from flightd.config import SCHEMA, check_files, load_vehicle_config, make_planner_params
from flightd.config_keys import KEYS, REQUIRED, Key, reference_markdown
from flightd.control.position import PositionGains
from flightd.planning.surround import PlannerParams

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

BASE = {
    "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
    "zenoh": {"listen": ["tcp/127.0.0.1:7451"], "connect": ["tcp/127.0.0.1:7447"]},
}


def write(directory, name: str, data) -> str:
    path = os.path.join(str(directory), name)
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(data, fh)
    return path


def with_value(data: dict, path: str, value) -> dict:
    out = copy.deepcopy(data)
    *sections, leaf = path.split(".")
    node = out
    for sec in sections:
        node = node.setdefault(sec, {})
    node[leaf] = value
    return out


def without(data: dict, path: str) -> dict:
    out = copy.deepcopy(data)
    *sections, leaf = path.split(".")
    node = out
    for sec in sections:
        node = node[sec]
    del node[leaf]
    return out


# ---- the reference and the declarations themselves -------------------------------------------


def test_committed_reference_equals_the_generated_one():
    with open(os.path.join(REPO, "docs", "config-reference.md"), encoding="utf-8") as fh:
        committed = fh.read()
    assert committed == reference_markdown(), (
        "docs/config-reference.md is stale: python -m flightd.config --markdown > docs/config-reference.md"
    )
    # one row per key, and the module's command prints the same text
    assert all(f"| `{k.path}` |" in committed for k in KEYS)
    out = subprocess.run(
        [sys.executable, "-m", "flightd.config", "--markdown"], capture_output=True, text=True, cwd=REPO
    )
    assert out.returncode == 0 and out.stdout == committed


def test_declarations_are_consistent():
    assert config_keys.check_declarations() == []
    assert len({k.path for k in KEYS}) == len(KEYS)


_SUFFIX_UNITS = {
    "_rad_s": "rad/s",
    "_m_s": "m/s",
    "_ms": "ms",
    "_hz": "Hz",
    "_deg": "deg",
    "_kg": "kg",
    "_norm": "0..1",
    "_m": "m",
    "_s": "s",
    "_n": "N",
}


@pytest.mark.parametrize("key", KEYS, ids=lambda k: k.path)
def test_unit_agrees_with_the_name(key: Key):
    leaf = key.path.rsplit(".", 1)[-1]
    suffix = next((s for s in _SUFFIX_UNITS if leaf.endswith(s)), None)
    if suffix is not None:
        assert key.unit == _SUFFIX_UNITS[suffix]
    if key.kind in ("str", "bool", "str_or_null", "list_str", "list_int"):
        assert key.unit == ""
    assert key.doc, f"{key.path} has no doc"


def test_the_typed_config_is_built_from_the_declarations(tmp_path):
    cfg = load_vehicle_config(write(tmp_path, "v.yaml", BASE))
    given = {
        "vehicle.id",
        "vehicle.mavlink_url",
        "vehicle.hover_thrust_norm",
        "zenoh.listen",
        "zenoh.connect",
    }
    sections = {f.name for f in dataclasses.fields(type(cfg)) if dataclasses.is_dataclass(f.type)}
    for key in KEYS:
        if key.attr is None or key.path in given or key.path == "mocap.self_key":
            continue
        owner, _, name = key.attr.rpartition(".")
        value = getattr(getattr(cfg, owner) if owner else cfg, name)
        expected = key.to_attr(key.default)
        np.testing.assert_array_equal(value, expected, err_msg=key.path)
        assert type(value) is type(expected), key.path
        if owner:
            # the section class's own default is the same declaration
            section_default = getattr(type(getattr(cfg, owner))(), name)
            np.testing.assert_array_equal(section_default, expected, err_msg=key.path)
    # each section class has a field for exactly its keys (control also holds the gains)
    for owner in sections:
        names = {f.name for f in dataclasses.fields(getattr(cfg, owner))}
        declared = {k.attr.rpartition(".")[2] for k in KEYS if k.attr and k.attr.rpartition(".")[0] == owner}
        assert names == declared | ({"gains"} if owner == "control" else set()), owner
    assert cfg.mocap_self_key == "mocap/uav1/pose"
    assert cfg.control.mocap_window_s == 0.0015 and cfg.control.mocap_hold_s == 0.001


def test_planner_and_gain_defaults_are_the_pure_cores(tmp_path):
    """No second copy: a config that names no planner or gain key plans and controls with the
    planner's and the controller's own defaults."""
    cfg = load_vehicle_config(write(tmp_path, "v.yaml", BASE))
    assert make_planner_params(cfg) == PlannerParams()
    core = PositionGains()
    for f in dataclasses.fields(PositionGains):
        np.testing.assert_array_equal(getattr(cfg.control.gains, f.name), getattr(core, f.name))
    # and every key that sets a core field names one that exists
    fed = {k.core.partition(".")[2] for k in KEYS if k.core.startswith("PlannerParams.")}
    assert fed <= {f.name for f in dataclasses.fields(PlannerParams)}
    assert {"rho", "gamma", "safety_distance_m", "target_distance_m", "altitude_m"} <= fed


def test_a_non_default_config_reaches_the_planner(tmp_path):
    cfg = load_vehicle_config(
        write(
            tmp_path,
            "v.yaml",
            {
                **BASE,
                "planner": {"rho": 2.0, "seed": 9, "own_position": "measured", "rate_hz": 10},
                "formation": {"direction": "cw", "circling_rate_rad_s": 0.2},
            },
        )
    )
    p = make_planner_params(cfg)
    assert (p.rho, p.seed, p.reference_leash_m, p.period_s) == (2.0, 9, 0.0, 0.1)
    assert p.circling_rate_rad_s == pytest.approx(-0.2)


# ---- every key, hostile (issue 13): cases generated from the declarations ---------------------

_WRONG = {
    "int": [(1.5, "expected an integer"), (True, "expected an integer"), ("3", "expected an integer")],
    "float": [("fast", "expected a number"), (True, "expected a number"), (None, "expected a number")],
    "bool": [("yes", "true or false"), (1, "true or false"), (None, "true or false")],
    "str": [(5, "expected a string"), (None, "expected a string"), (["a"], "expected a string")],
    "str_or_null": [(5, "expected a string"), (["a"], "expected a string")],
    "list_str": [([1], "list of strings"), ("tcp/127.0.0.1:1", "list of strings")],
    "list_int": [(["a"], "list of integers"), (2, "list of integers"), ([True], "list of integers")],
    "vec3": [([1, 2], "3 numbers"), ([1, "a", 3], "3 numbers"), (5, "3 numbers")],
    "float_or_vec3": [("x", "3 numbers"), ([1, 2], "3 numbers"), (True, "3 numbers")],
}


def _num_text(x, key: Key) -> str:
    return str(int(x)) if key.kind == "int" else f"{x:g}"


def _cases() -> list[tuple[str, Key, dict, str]]:
    """(case id, key, vehicle file data, words the reason must hold), from the declarations."""
    out = []
    for key in KEYS:
        for i, (value, words) in enumerate(_WRONG[key.kind]):
            out.append((f"{key.path}-type{i}", key, with_value(BASE, key.path, value), words))
        if key.kind == "float":
            for value in (math.nan, math.inf):
                out.append((f"{key.path}-{value}", key, with_value(BASE, key.path, value), "must be finite"))
        if key.lo is not None:
            below = key.lo if key.lo_open else key.lo - 1
            sign = ">" if key.lo_open else ">="
            words = f"must be {sign} {_num_text(key.lo, key)}"
            out.append((f"{key.path}-below", key, with_value(BASE, key.path, below), words))
        if key.hi is not None:
            above = key.hi if key.hi_open else key.hi + 1
            sign = "<" if key.hi_open else "<="
            words = f"must be {sign} {_num_text(key.hi, key)}"
            out.append((f"{key.path}-above", key, with_value(BASE, key.path, above), words))
        if key.choices:
            out.append((f"{key.path}-choice", key, with_value(BASE, key.path, "nonsense"), "must be one of"))
        if key.required:
            out.append((f"{key.path}-missing", key, without(BASE, key.path), "required key is missing"))
        # an unknown sibling: the key's name with one letter more, and the key as the suggestion
        sibling = key.path + "x"
        out.append(
            (f"{key.path}-unknown", sibling, with_value(BASE, sibling, 1), f"did you mean {key.path}?")
        )
    return out


CASES = _cases()


def _key_path(key) -> str:
    return key if isinstance(key, str) else key.path


def test_every_key_has_every_applicable_case():
    ids = {c[0] for c in CASES}
    for key in KEYS:
        assert f"{key.path}-type0" in ids and f"{key.path}-unknown" in ids
        assert (f"{key.path}-below" in ids) == (key.lo is not None)
        assert (f"{key.path}-above" in ids) == (key.hi is not None)
        assert (f"{key.path}-missing" in ids) == (key.default is REQUIRED)
    assert sum(k.required for k in KEYS) == 2 and sum(k.has_range for k in KEYS) > 40


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_every_key_refused_with_file_and_key_path(tmp_path, case):
    _, key, data, words = case
    path = write(tmp_path, "v.yaml", data)
    configs, problems = check_files([path])
    assert configs == []
    hits = [r for f, k, r in problems if f == path and k == _key_path(key)]
    assert hits, f"no problem for {_key_path(key)}: {problems}"
    assert any(words in r for r in hits), hits


@pytest.mark.parametrize(
    "key", [k for k in KEYS if k.path not in ("include", "vehicle.id")], ids=lambda k: k.path
)
def test_a_bad_key_in_the_fleet_file_is_blamed_on_the_fleet_file(tmp_path, key):
    value, words = _WRONG[key.kind][0]
    fleet = write(tmp_path, "fleet.yaml", with_value({}, key.path, value))
    data = copy.deepcopy(BASE)
    if key.path in ("vehicle.mavlink_url", "vehicle.hover_thrust_norm", "zenoh.listen", "zenoh.connect"):
        data = without(data, key.path)  # the vehicle file would win the merge
    data["include"] = "fleet.yaml"
    path = write(tmp_path, "v.yaml", data)
    _, problems = check_files([path])
    hits = [(f, r) for f, k, r in problems if k == key.path]
    assert hits and all(f == fleet for f, _ in hits), problems
    assert any(words in r for _, r in hits), hits


def test_every_key_refused_by_the_cli_in_one_run(tmp_path):
    """The same generated cases through ``flightd check`` as a process: one line per problem,
    ``FILE: KEY.PATH: reason``, exit 2."""
    files = []
    for i, (_, key, data, words) in enumerate(CASES):
        files.append((write(tmp_path, f"c{i:04d}.yaml", data), _key_path(key), words))
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "check", *(f for f, _, _ in files)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 2
    lines = r.stderr.splitlines()
    by_prefix: dict[str, list[str]] = {}
    for ln in lines:
        file, _, rest = ln.partition(": ")
        by_prefix.setdefault(file, []).append(rest)
    for file, key_path, words in files:
        got = [rest for rest in by_prefix.get(file, []) if rest.startswith(f"{key_path}: ")]
        assert got and any(words in g for g in got), (file, key_path, by_prefix.get(file))
    assert lines[-1] == f"{len(lines) - 1} problem(s) in {len(files)} file(s)"


# ---- layering ----------------------------------------------------------------------------------

_FORBIDDEN = ("flightd.vehicle", "flightd.io", "flightd.scenario", "sim")


def _imports(path: str, module: str) -> set[str]:
    """Every module an import statement in ``path`` names (anywhere in the file)."""
    with open(path, encoding="utf-8") as fh:
        tree = ast.parse(fh.read(), path)
    out: set[str] = set()
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)
    return out


def _module_file(name: str) -> str | None:
    rel = os.path.join(REPO, *name.split("."))
    for cand in (rel + ".py", os.path.join(rel, "__init__.py")):
        if os.path.isfile(cand):
            return cand
    return None


def test_config_sits_below_the_daemon():
    """flightd/config.py, and every flightd module it reaches, imports nothing from the vehicle,
    io, scenario or simulator packages."""
    todo, seen = ["flightd.config"], set()
    bad = []
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        path = _module_file(mod)
        if path is None:
            continue
        for name in _imports(path, mod):
            if any(name == f or name.startswith(f + ".") for f in _FORBIDDEN):
                bad.append(f"{mod} imports {name}")
            elif name.startswith("flightd"):
                todo.append(name)
    assert {"flightd.config_keys", "flightd.timing", "flightd.planning.surround"} <= seen
    assert bad == []


def test_the_schema_tree_is_the_declarations():
    def leaves(node, prefix=""):
        for k, v in node.items():
            if isinstance(v, dict):
                yield from leaves(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    assert [(p, k) for p, k in leaves(SCHEMA)] == [(k.path, k) for k in KEYS]
