"""Small YAML spec strings for the law / analysis tests (not a test module).

``spec_text(plant, **controller)`` assembles a spec from one of the plants below and controller
options given as (nested) keyword mappings, e.g.
``spec_text("nonaffine2", coupling="paper", nn={"nodes": 3})``.
"""

from __future__ import annotations

from pathlib import Path

import yaml

#: The smallest usable spec (N = 1); tests change one line of it.
TINY = """\
name: tiny
states: [x1]
input: u
dynamics:
  x1: -x1 + (1 + 0.5*x1^2)*u
reference: 0.5*sin(t)
initial_state: [0.2]
box: {x1: [-2, 2], u: [-10, 10]}
controller: {kb: 1.5, nn: {nodes: 3}}
simulation: {t_final: 1}
"""

#: plant fragments: states, input, dynamics (YAML lines), box, initial state
PLANTS: dict[str, dict] = {
    # N = 2, affine everywhere
    "affine2": {
        "states": ["x1", "x2"],
        "input": "u",
        "dynamics": {"x1": "x2 + 0.3*sin(x1)", "x2": "(2 + cos(x1))*u + x1*x2"},
        "box": {"x1": [-2, 2], "x2": [-3, 3], "u": [-10, 10]},
        "initial_state": [0.2, 0.0],
    },
    # N = 2 (affine / invert) or 3 (extend): non-affine middle step and non-affine input
    "nonaffine2": {
        "states": ["x1", "x2"],
        "input": "u",
        "dynamics": {"x1": "x1 + x2 + x2^3/5", "x2": "x1*x2 + u + u^3/7"},
        "box": {"x1": [-2, 2], "x2": [-3, 3], "u": [-10, 10]},
        "initial_state": [0.3, 0.0],
    },
    # N = 3: non-affine at step 2, affine input
    "mixed3": {
        "states": ["x1", "x2", "x3"],
        "input": "u",
        "dynamics": {
            "x1": "x2 + 0.2*x1^2",
            "x2": "0.5*sin(x1) + x3 + x3^3/7 + exp(-x2^2)",
            "x3": "x1*x2 + (1.5 + 0.5*tanh(x3))*u",
        },
        "box": {"x1": [-2, 2], "x2": [-3, 3], "x3": [-6, 6], "u": [-10, 10]},
        "initial_state": [0.5, 0.0, 0.0],
    },
    # N = 2, integrators: structurally sparse jacobians (df_1/dx_1 = 0, df_2/dx_* = 0)
    "integrators2": {
        "states": ["x1", "x2"],
        "input": "u",
        "dynamics": {"x1": "x2", "x2": "u"},
        "box": {"x1": [-2, 2], "x2": [-3, 3], "u": [-10, 10]},
        "initial_state": [0.2, 0.0],
    },
    # N = 3, non-affine steps whose f_i does not depend on x_1..x_i (sparse jacobians at
    # Newton steps, where the implicit-function rule needs every df_i/dx_j)
    "sparse3": {
        "states": ["x1", "x2", "x3"],
        "input": "u",
        "dynamics": {"x1": "x2 + x2^3/5", "x2": "x3 + 0.1*x3^3", "x3": "u"},
        "box": {"x1": [-2, 2], "x2": [-3, 3], "x3": [-6, 6], "u": [-10, 10]},
        "initial_state": [0.2, 0.0, 0.0],
    },
    # N = 1, affine
    "scalar1": {
        "states": ["x1"],
        "input": "u",
        "dynamics": {"x1": "-x1 + (1 + 0.5*x1^2)*u"},
        "box": {"x1": [-2, 2], "u": [-10, 10]},
        "initial_state": [0.2],
    },
}

BASE_CONTROLLER = {
    "kb": [1.5, 4, 30, 100],
    "nn": {"nodes": 3, "width": 1.0},
    "adaptation": {"mu": 3, "ramp": 0, "theta0": 0},
}


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def spec_text(
    plant: str = "affine2",
    *,
    name: str = "tiny",
    reference: str = "sin(t)",
    t_final: float = 5.0,
    kb_len: int | None = None,
    **controller,
) -> str:
    """A complete spec. ``kb_len`` trims the default kb list to the chain length (auto: by
    plant and input mode); pass ``kb=...`` to override it completely."""
    p = PLANTS[plant]
    ctl = _merge(BASE_CONTROLLER, controller)
    if "kb" not in controller:
        n = len(p["states"])
        if kb_len is None:
            mode = ctl.get("input", "auto")
            kb_len = n + 1 if mode == "extend" or (mode == "auto" and plant == "nonaffine2") else n
        ctl["kb"] = BASE_CONTROLLER["kb"][:kb_len]
    doc = {
        "name": name,
        "states": p["states"],
        "input": p["input"],
        "dynamics": p["dynamics"],
        "reference": reference,
        "initial_state": p["initial_state"],
        "box": p["box"],
        "controller": ctl,
        "simulation": {"t_final": t_final},
    }
    return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)


def write_spec(tmp_path: Path, text: str, name: str = "spec.yaml") -> Path:
    path = Path(tmp_path) / name
    path.write_text(text, encoding="utf-8")
    return path


def analyze_text(text: str, source: str = "tiny.yaml"):
    """spec_from_text + analyze (imports deferred so that collection stays light)."""
    from fxtgen.analysis.analyze import analyze
    from fxtgen.spec.load import spec_from_text

    return analyze(spec_from_text(text, source))


def line_of(text: str, needle: str) -> int:
    """1-based line number of the first line containing ``needle``."""
    for k, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return k
    raise ValueError(needle)


def write(path: Path, text: str) -> Path:
    """``text`` into ``path`` (its folders created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file below ``directory``: relative path -> bytes (to show nothing changed)."""
    return {
        p.relative_to(directory).as_posix(): p.read_bytes()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }
