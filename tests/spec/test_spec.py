"""Spec front end: expression parser, YAML/dict validation, error places and messages."""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict
from pathlib import Path

import pytest
from specs import spec_text

from fxtgen.analysis.analyze import analyze
from fxtgen.errors import FxtError, SpecError
from fxtgen.model.expr import Binary, Call, Neg, Num, Var, to_text
from fxtgen.model.problem import Where
from fxtgen.model.settings import ActuatorSettings, SimulationSettings
from fxtgen.spec.load import CONTROLLER_KEYS, load_spec, spec_from_dict, spec_from_text
from fxtgen.spec.parser import constant_value, parse_expr

ROOT = Path(__file__).resolve().parents[2]
HERE = Where("f.yaml", 3, 7, "dynamics.x1")

BASE = """\
name: demo
states: [x1, x2]
input: u
parameters: {a: 2.0}
dynamics:
  x1: x2
  x2: a*x1 + u
reference: sin(t)
initial_state: [0.5, 0]
box: {x1: [-2, 2], x2: [-3, 3]}
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def edit(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def error(tmp_path: Path, text: str) -> str:
    path = write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    return str(info.value).replace(str(path), "F")


def parse_error(text: str, allowed: set[str] | None = None) -> str:
    with pytest.raises(SpecError) as info:
        parse_expr(text, {"x", "a"} if allowed is None else allowed, HERE)
    return str(info.value)


# -- parser: structure -------------------------------------------------------------------


def test_unary_minus_binds_looser_than_power() -> None:
    assert parse_expr("-x^2", {"x"}, HERE) == Neg(Binary("^", Var("x"), Num(2.0)))
    assert parse_expr("-x**2", {"x"}, HERE) == Neg(Binary("^", Var("x"), Num(2.0)))


def test_power_is_right_associative() -> None:
    tree = parse_expr("2^3^2", set(), HERE)
    assert tree == Binary("^", Num(2.0), Binary("^", Num(3.0), Num(2.0)))
    assert constant_value(tree, HERE) == 512.0
    assert constant_value(parse_expr("2**3**2", set(), HERE), HERE) == 512.0


def test_left_associative_products_and_sums() -> None:
    assert parse_expr("a*b/c", {"a", "b", "c"}, HERE) == Binary(
        "/", Binary("*", Var("a"), Var("b")), Var("c")
    )
    assert parse_expr("a-b-c", {"a", "b", "c"}, HERE) == Binary(
        "-", Binary("-", Var("a"), Var("b")), Var("c")
    )
    assert parse_expr("a+b*c", {"a", "b", "c"}, HERE) == Binary(
        "+", Var("a"), Binary("*", Var("b"), Var("c"))
    )


def test_signed_exponent_and_unary_plus() -> None:
    assert parse_expr("2^-1", set(), HERE) == Binary("^", Num(2.0), Neg(Num(1.0)))
    assert constant_value(parse_expr("2^-1*3", set(), HERE), HERE) == 1.5
    assert parse_expr("+x", {"x"}, HERE) == Var("x")
    assert parse_expr("--x", {"x"}, HERE) == Neg(Neg(Var("x")))


def test_numbers_and_calls() -> None:
    assert parse_expr(".5", set(), HERE) == Num(0.5)
    assert parse_expr("1e-3", set(), HERE) == Num(0.001)
    assert parse_expr("2.5E+2", set(), HERE) == Num(250.0)
    assert parse_expr("atan2(x, sin(a))", {"x", "a"}, HERE) == Call(
        "atan2", (Var("x"), Call("sin", (Var("a"),)))
    )
    assert constant_value(parse_expr("max(-1, 2) + sqrt(16)", set(), HERE), HERE) == 6.0


def test_nodes_carry_file_positions() -> None:
    tree = parse_expr("x + sin(a)", {"x", "a"}, HERE)
    assert isinstance(tree, Binary)
    assert tree.pos == (3, 9)
    assert tree.left.pos == (3, 7)
    assert tree.right.pos == (3, 11)
    assert tree.right.args[0].pos == (3, 15)


def test_roundtrip_through_to_text() -> None:
    tree = parse_expr("-x^2 + a*(x - 1)/3", {"x", "a"}, HERE)
    assert parse_expr(to_text(tree), {"x", "a"}, HERE) == tree


# -- parser: errors (positions relative to HERE = f.yaml:3:7) --------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("x + y", "f.yaml:3:11: dynamics.x1: unknown name 'y'; valid names here: a, x"),
        ("x + aa", "f.yaml:3:11: dynamics.x1: unknown name 'aa' (did you mean 'a'?)"),
        (
            "sinn(x)",
            "f.yaml:3:7: dynamics.x1: unknown function 'sinn' (did you mean 'sin'?); "
            "allowed functions: sin, cos, tan,",
        ),
        ("sin(x, a)", "f.yaml:3:7: dynamics.x1: sin takes 1 argument, got 2"),
        ("min(x)", "f.yaml:3:7: dynamics.x1: min takes 2 arguments, got 1"),
        (
            "np.sin(x)",
            "f.yaml:3:7: dynamics.x1: attribute access 'np.sin' is not allowed in an expression",
        ),
        ("x[0]", "f.yaml:3:8: dynamics.x1: '[' (indexing) is not allowed in an expression"),
        ("import os", "f.yaml:3:7: dynamics.x1: 'import' is not allowed in an expression"),
        ("x + 'a'", "f.yaml:3:11: dynamics.x1: string 'a' is not allowed in an expression"),
        ("x == 1", "f.yaml:3:9: dynamics.x1: '==' (comparison) is not allowed in an expression"),
        ("lambda: x", "f.yaml:3:7: dynamics.x1: 'lambda' is not allowed in an expression"),
        ("x // 2", "f.yaml:3:9: dynamics.x1: '//' (floor division) is not allowed"),
        ("(x + a", "f.yaml:3:7: dynamics.x1: unbalanced parenthesis: '(' is never closed"),
        ("x + a)", "f.yaml:3:12: dynamics.x1: unbalanced parenthesis: ')' has no matching '('"),
        ("sin(x", "f.yaml:3:10: dynamics.x1: unbalanced parenthesis: '(' of sin( is never closed"),
        ("x a", "f.yaml:3:9: dynamics.x1: missing operator before 'a'"),
        (
            "2x",
            "f.yaml:3:7: dynamics.x1: missing operator in '2x' (implicit multiplication is "
            "not allowed: write 2*x)",
        ),
        ("x +", "f.yaml:3:10: dynamics.x1: expression ends unexpectedly"),
        ("", "f.yaml:3:7: dynamics.x1: empty expression"),
        ("   ", "f.yaml:3:7: dynamics.x1: empty expression"),
        (
            "x * * a",
            "f.yaml:3:11: dynamics.x1: expected a number, a name, '(' or a function call, "
            "found '*'",
        ),
        ("sin + x", "f.yaml:3:7: dynamics.x1: 'sin' is a function: call it as sin(...)"),
        ("x(a)", "f.yaml:3:7: dynamics.x1: 'x' is not a function"),
        ("1.2.3", "f.yaml:3:7: dynamics.x1: malformed number '1.2.3'"),
        ("x,a", "f.yaml:3:8: dynamics.x1: ',' is only allowed between the arguments"),
        ("x +\n  $", "f.yaml:4:9: dynamics.x1: '$' (dollar sign) is not allowed"),
    ],
)
def test_parse_errors(text: str, expected: str) -> None:
    assert expected in parse_error(text)


@pytest.mark.parametrize(
    ("text", "allowed", "expected"),
    [
        (
            "10ms",
            set(),
            "'10ms': numbers in a spec carry no unit; times are in seconds: write 0.01",
        ),
        ("1 ms", set(), "f.yaml:3:7: dynamics.x1: '1ms': numbers in a spec carry no unit; times "),
        ("2min", set(), "times are in seconds: write 120"),
        ("12V", set(), "'12V': numbers in a spec carry no unit; write 12 in the model's own units"),
        ("2m", {"x"}, "'2m': numbers in a spec carry no unit"),
        # a name of the spec is a missing operator, not a unit
        ("2m", {"m"}, "missing operator in '2m' (implicit multiplication is not allowed"),
        ("1 ms + 2", set(), "missing operator before 'ms'"),
    ],
)
def test_a_number_with_a_unit_says_numbers_carry_none(text, allowed, expected) -> None:
    """`lag: 10ms` said `write 10*ms`, which then failed on the unknown name 'ms'."""
    assert expected in parse_error(text, allowed)


def test_parse_error_without_file_line_quotes_the_column() -> None:
    with pytest.raises(SpecError) as info:
        parse_expr("x + y", {"x"}, Where("<python>", key="dynamics.x1"))
    assert str(info.value) == (
        "<python>: dynamics.x1: unknown name 'y'; valid names here: x (at column 5 of 'x + y')"
    )


def test_hints_explain_deliberately_missing_names() -> None:
    assert "f.yaml:3:11: dynamics.x1: 't' is not allowed here: because" in str(
        pytest.raises(SpecError, parse_expr, "x + t", {"x"}, HERE, {"t": "because"}).value
    )


def test_constant_value_errors() -> None:
    with pytest.raises(SpecError, match="cannot evaluate"):
        constant_value(parse_expr("1/0", set(), HERE), HERE)
    with pytest.raises(SpecError, match="cannot evaluate"):
        constant_value(parse_expr("sqrt(-1)", set(), HERE), HERE)


# -- SpecError ---------------------------------------------------------------------------


def test_spec_error_formats_one_or_many_problems() -> None:
    one = SpecError(Where("s.yaml", 2, 5, "input"), "bad")
    assert isinstance(one, FxtError)
    assert str(one) == "s.yaml:2:5: input: bad"
    many = SpecError.many(
        [(Where("s.yaml", 2, 5, "input"), "bad"), (Where("s.yaml", 7, 1, ""), "worse")]
    )
    assert str(many) == "s.yaml:2:5: input: bad\ns.yaml:7:1: worse"
    assert many.where.line == 2 and many.message == "bad" and len(many.problems) == 2


# -- happy paths -------------------------------------------------------------------------


def test_example_spec_parses() -> None:
    path = ROOT / "examples" / "paper_example_a.yaml"
    spec = load_spec(path)
    assert spec.name == "paper_example_a"
    assert spec.states == ("x1", "x2", "x3") and spec.input == "u"
    assert spec.parameters == {"s1": 1.0, "s2": 1.0, "s3": 1.0}
    assert spec.plant is None
    assert spec.plant_parameters == {"s1": 0.8, "s2": 1.2, "s3": 0.9}
    assert spec.reference == Call("sin", (Var("t"),))
    assert spec.initial_state == (1.0, 0.0, 0.0)
    assert spec.box == {"x1": (-2.0, 2.0), "x2": (-2.0, 2.0), "x3": (-6.0, 6.0)}
    assert to_text(spec.dynamics[2]) == "(s3 * (((x1 + (x1 * x2)) + x3) + u))"
    assert (
        to_text(spec.dynamics[1])
        == "(s2 * (((((2.0 * x1) * x2) * (sin(x1) + (x2 ^ 2.0))) + x3) + ((x3 ^ 3.0) / 7.0)))"
    )
    assert asdict(spec.controller) == {
        "law": "fxt",
        "p": 0.6,
        "q": 1.6666666666666667,
        "k": 1.0,
        "kp": 1.0,
        "kq": 1.0,
        "kb": (1.5, 5.0, 50.0),
        "kb_floor": "auto",
        "kb_box": 1.0,
        "kb_ratio": 4.0,
        "coupling": "exact",
        "compensation": "model",
        "robust": "tanh",
        "nonsingular_eps": 0.05,
        "nodes": 5,
        "width": 1.0,
        "centres": None,
        "mu": 30.0,
        "rho_p": 0.0003,
        "rho_q": 0.0003,
        "eps": 0.01,
        "a": 1.0,
        "ramp": 2.0,
        "theta0": 0.0,
        "input_mode": "auto",
        "sample_time": 0.001,
        "u0": 0.0,
        "newton_max_iter": 20,
        "newton_tol": 1e-12,
        "filter_omega": 50.0,
        "filter_damping": 0.9,
        "quad_nodes": 4,
        "fallback": 0.1,
        "blf_k": "auto",
        "transition": "auto",
        "transition_match": "derivatives",
        "theta_max": "none",
        "flow": "compensated",
        "gains": "auto",
        "k_rate": 1.0,
    }
    assert spec.actuator == ActuatorSettings(max=None, rate=None, lag=None, delay=None)
    assert spec.simulation == SimulationSettings(t_final=20.0, mode="sampled")
    assert spec.text_hash == hashlib.sha256(path.read_bytes()).hexdigest()
    assert spec.source == str(path)
    assert str(spec.where["controller.kb"]).endswith("paper_example_a.yaml:27:7: controller.kb")
    assert str(spec.where["controller.kb[2]"]).endswith(":27:13: controller.kb[2]")
    assert str(spec.where["controller.nodes"]).endswith(":32:15: controller.nn.nodes")
    assert str(spec.where["dynamics.x2"]).endswith(":14:7: dynamics.x2")


def test_defaults(tmp_path: Path) -> None:
    path = write(tmp_path, BASE)
    spec = load_spec(path)
    assert tuple(asdict(spec.controller)) == CONTROLLER_KEYS
    assert spec.controller.q == pytest.approx(5 / 3)
    assert spec.controller.kb == "auto"
    assert spec.controller.nonsingular_eps == 0.05
    assert spec.simulation == SimulationSettings(t_final=20.0, mode="sampled")
    assert spec.dynamics == (Var("x2"), Binary("+", Binary("*", Var("a"), Var("x1")), Var("u")))
    assert spec.where["controller.kb"] == Where(str(path), 0, 0, "controller.kb")
    assert spec.where["initial_state"].line == 9 and spec.where["box.x2"].col == 24


def test_controller_values_and_constant_expressions(tmp_path: Path) -> None:
    text = (
        BASE
        + """\
controller:
  q: 5/3
  kb: [auto, 2]
  mu: 3
  nonsingular: none
  nn: {nodes: 3, centres: [[0, 0, 1], [1, 1, 2]]}
  adaptation: {mu: [1, 2], theta0: 0.5}
  newton: {max_iter: 5, tol: 1e-9}
  filter: {omega: 2^5}
  input: extend
  compensation: none
simulation: {t_final: 1.5, mode: continuous}
"""
    )
    text = text.replace("  mu: 3\n", "")
    spec = load_spec(write(tmp_path, text))
    c = spec.controller
    assert c.q == 5 / 3
    assert c.kb == ("auto", 2.0)
    assert c.nonsingular_eps is None
    assert c.nodes == 3 and isinstance(c.nodes, int)
    assert c.centres == ((0.0, 0.0, 1.0), (1.0, 1.0, 2.0))
    assert c.mu == (1.0, 2.0) and c.theta0 == 0.5
    assert c.newton_max_iter == 5 and c.newton_tol == 1e-9
    assert c.filter_omega == 32.0 and c.filter_damping == 0.9
    assert c.input_mode == "extend" and c.compensation == "none"
    assert spec.simulation == SimulationSettings(t_final=1.5, mode="continuous")


def test_plant_short_form_allows_t_and_reference_input(tmp_path: Path) -> None:
    text = edit("reference: sin(t)", "reference: input") + "plant: {x2: a*x1 + u + sin(t)}\n"
    spec = load_spec(write(tmp_path, text))
    assert spec.reference is None
    assert spec.plant is not None and spec.plant[0] == Var("x2")
    assert "t" in to_text(spec.plant[1]) and spec.plant_parameters == {}


def test_plant_long_form(tmp_path: Path) -> None:
    text = BASE + "plant:\n  parameters: {a: 3}\n  dynamics: {x1: 1.1*x2}\n"
    spec = load_spec(write(tmp_path, text))
    assert spec.plant_parameters == {"a": 3.0}
    assert spec.plant == (Binary("*", Num(1.1), Var("x2")), spec.dynamics[1])
    assert spec.where["plant.x1"] == spec.where["plant.dynamics.x1"]


def test_multiline_and_quoted_expressions_keep_positions(tmp_path: Path) -> None:
    text = edit("  x2: a*x1 + u", '  x2: "a*x1 + uu"')
    assert "F:7:15: dynamics.x2: unknown name 'uu'" in error(tmp_path, text)
    text = edit("  x2: a*x1 + u", "  x2: a*x1 +\n    uu")
    assert "F:8:5: dynamics.x2: unknown name 'uu'" in error(tmp_path, text)
    text = edit("  x2: a*x1 + u", "  x2: |\n    a*x1\n      + uu")
    assert "F:9:9: dynamics.x2: unknown name 'uu'" in error(tmp_path, text)


def test_spec_from_dict() -> None:
    data = {
        "name": "d",
        "states": ["x"],
        "input": "u",
        "dynamics": {"x": "-x + u"},
        "reference": 0,
        "initial_state": [0],
        "box": {"x": [-1, 1]},
        "controller": {"k": "3/2", "kb": [2]},
    }
    spec = spec_from_dict(data)
    assert spec.dynamics == (Binary("+", Neg(Var("x")), Var("u")),)
    assert spec.reference == Num(0.0)
    assert spec.controller.k == 1.5 and spec.controller.kb == (2.0,)
    assert spec.source == "<python>" and len(spec.text_hash) == 64
    assert spec_from_dict(dict(data)).text_hash == spec.text_hash
    tree = spec_from_dict({**data, "dynamics": {"x": Neg(Var("u"))}}).dynamics[0]
    assert tree == Neg(Var("u"))
    with pytest.raises(SpecError) as info:
        spec_from_dict({**data, "controller": {"k": 0.2}, "dynamics": {"x": "x + y"}})
    assert str(info.value) == (
        "<python>: dynamics.x: unknown name 'y'; valid names here: u, x (at column 5 of "
        "'x + y')\n"
        "<python>: controller.k: 0.2 is not > 1/2 (the contract requires k_i > 1/2)"
    )


def test_spec_from_text_names_the_source() -> None:
    with pytest.raises(SpecError, match=r"^mem:3:8: input: input name: 'int' is a reserved"):
        spec_from_text(edit("input: u", "input: int"), "mem")


# -- spec errors ---------------------------------------------------------------------------


def test_yaml_syntax_error(tmp_path: Path) -> None:
    msg = error(tmp_path, edit("states: [x1, x2]", "states: [x1, x2"))
    assert msg.startswith("F:3:6: YAML syntax error: while parsing a flow sequence")


def test_empty_and_non_mapping_spec(tmp_path: Path) -> None:
    assert (
        error(tmp_path, "") == "F:1:1: the spec is empty: expected a mapping with keys "
        "name, states, input, parameters, dynamics, plant, reference, initial_state, box, "
        "controller, simulation, robustness, campaign, actuator, sensors, units, constraints, "
        "tunable"
    )
    assert error(tmp_path, "- 1\n").startswith("F:1:1: expected a mapping with keys name,")


def test_units(tmp_path: Path) -> None:
    """`units:` maps states and the input to short texts; anything else is a placed error."""
    p = tmp_path / "u.yaml"
    p.write_text(BASE + "units: {x1: rad, x2: rad/s, u: N m}\n")
    assert load_spec(p).units == {"x1": "rad", "x2": "rad/s", "u": "N m"}
    assert load_spec(p).units == analyze(load_spec(p)).chain.units
    msg = error(tmp_path, BASE + "units: {x1: rad, v: m}\n")
    assert ":11:" in msg and "units.v: unknown key 'v'; valid states or input: x1, x2, u" in msg
    assert "units.x2: a unit is a short text" in error(tmp_path, BASE + "units: {x2: [1]}\n")
    assert "1..32 printable" in error(tmp_path, BASE + f"units: {{x1: {'m' * 33}}}\n")
    # a control character: it said 'got 3' for "rad\n" (its length after trimming)
    assert (
        "units.x1: a unit is 1..32 printable characters, got 'rad\\n' (3 after trimming, with a "
        "non-printable character)"
    ) in error(tmp_path, BASE + 'units: {x1: "rad\\n"}\n')


def test_unknown_and_missing_top_keys(tmp_path: Path) -> None:
    msg = error(tmp_path, BASE.replace("input: u\n", "") + "contoller: {}\n")
    assert "F:1:1: input: missing required key 'input'" in msg
    assert (
        "F:10:1: contoller: unknown key 'contoller' (did you mean 'controller'?); valid "
        "keys: name, states, input, parameters,"
    ) in msg


def test_duplicate_key(tmp_path: Path) -> None:
    msg = error(tmp_path, BASE + "name: again\n")
    assert msg == "F:11:1: name: duplicate key 'name' (first given at line 1)"


def test_bad_names(tmp_path: Path) -> None:
    assert (
        error(tmp_path, edit("name: demo", "name: 3d"))
        == "F:1:7: name: name: '3d' is not a valid name (letters, digits and _, not starting "
        "with a digit)"
    )
    assert (
        error(tmp_path, edit("name: demo", "name: static"))
        == "F:1:7: name: name: 'static' is a reserved word of C or Python"
    )
    msg = error(tmp_path, edit("states: [x1, x2]", "states: [x1, t, sin, x1]"))
    assert "F:2:14: states[2]: state name: 't' is reserved (time)" in msg
    assert "F:2:17: states[3]: state name: 'sin' is the name of a function" in msg
    assert "F:2:22: states[4]: duplicate state 'x1'" in msg
    assert (
        error(tmp_path, edit("input: u", "input: x1"))
        == "F:3:8: input: the input 'x1' has the name of a state"
    )
    assert (
        error(tmp_path, edit("{a: 2.0}", "{a: 2.0, x1: 2.0}"))
        == "F:4:22: parameters.x1: parameter 'x1' has the name of a state or of the input"
    )


def test_dynamics_missing_and_extra(tmp_path: Path) -> None:
    msg = error(tmp_path, edit("  x2: a*x1 + u", "  xx2: a*x1 + u"))
    assert "F:7:3: dynamics.xx2: 'xx2' is not a state (did you mean 'x2'?); states: x1, x2" in msg
    assert "F:6:3: dynamics: missing an expression for x2 (one entry per state: x1, x2)" in msg


def test_time_not_allowed_in_nominal_dynamics(tmp_path: Path) -> None:
    msg = error(tmp_path, edit("  x2: a*x1 + u", "  x2: a*x1 + u + sin(t)"))
    assert msg == (
        "F:7:22: dynamics.x2: 't' is not allowed here: the nominal model "
        "(dynamics) must be time-invariant; time-varying disturbances belong in "
        "plant:"
    )


def test_unknown_name_in_dynamics_lists_valid_names(tmp_path: Path) -> None:
    msg = error(tmp_path, edit("  x2: a*x1 + u", "  x2: aa*x1 + u"))
    assert msg == (
        "F:7:7: dynamics.x2: unknown name 'aa' (did you mean 'a'?); valid names here: a, u, x1, x2"
    )


def test_reference_errors(tmp_path: Path) -> None:
    assert (
        error(tmp_path, edit("reference: sin(t)", "reference: sin(x1)"))
        == "F:8:16: reference: 'x1' is not allowed here: the reference may depend only on t "
        "and the parameters"
    )
    assert error(tmp_path, edit("reference: sin(t)", "reference: np.sin(t)")).startswith(
        "F:8:12: reference: attribute access 'np.sin' is not allowed in an expression"
    )


def test_plant_errors(tmp_path: Path) -> None:
    msg = error(tmp_path, BASE + "plant:\n  parameters: {aa: 3}\n  dynamics: {x3: u}\n")
    assert (
        "F:12:16: plant.parameters.aa: 'aa' is not a parameter of the model (did you "
        "mean 'a'?); the plant can only override existing ones (parameters: a)"
    ) in msg
    assert "F:13:14: plant.dynamics.x3: 'x3' is not a state" in msg
    msg = error(tmp_path, BASE + "plant:\n  parameters: {a: 3}\n  dynamic: {}\n")
    assert "F:13:3: plant.dynamic: unknown key 'dynamic' (did you mean 'dynamics'?)" in msg


def test_initial_state_and_box_errors(tmp_path: Path) -> None:
    assert (
        error(tmp_path, edit("[0.5, 0]", "[0.5]"))
        == "F:9:16: initial_state: expected 2 numbers (one per state x1, x2), got 1 values"
    )
    assert (
        error(tmp_path, edit("[0.5, 0]", "[0.5, yes]"))
        == "F:9:22: initial_state[2]: expected a number, got the boolean yes"
    )
    msg = error(tmp_path, edit("box: {x1: [-2, 2], x2: [-3, 3]}", "box: {x1: [2, -2], y: [0, 1]}"))
    assert "F:10:6: box: missing the box of x2 (every state needs [lo, hi])" in msg
    assert "F:10:20: box.y: unknown key 'y'" in msg
    assert "F:10:11: box.x1: [2, -2]: need lo < hi" in msg


def test_controller_ranges(tmp_path: Path) -> None:
    def ctl(body: str) -> str:
        return error(tmp_path, BASE + "controller:\n" + body)

    assert (
        ctl("  k: 0.3\n")
        == "F:12:6: controller.k: 0.3 is not > 1/2 (the contract requires k_i > 1/2)"
    )
    assert ctl("  p: 1.2\n  q: 1\n") == (
        "F:12:6: controller.p: 1.2 is not < 1 (need 0 < p < 1 "
        "< q)\nF:13:6: controller.q: 1 is not > 1 (need 0 < p "
        "< 1 < q)"
    )
    assert ctl("  kp: 0\n") == "F:12:7: controller.kp: 0 is not > 0 (kp must be a number > 0)"
    assert (
        ctl("  kb: [2, -1]\n")
        == "F:12:11: controller.kb[2]: -1 is not > 0 (kb must be a number > 0)"
    )
    assert (
        ctl("  kb: autoo\n")
        == "F:12:7: controller.kb: expected a number > 0 or 'auto', got 'autoo' (did you mean "
        "'auto'?)"
    )
    assert (
        ctl("  nn: {nodes: 1}\n")
        == "F:12:15: controller.nn.nodes: 1 is not >= 2 (nodes must be an integer >= 2)"
    )
    assert (
        ctl("  nn: {nodes: 2.5}\n") == "F:12:15: controller.nn.nodes: expected an integer, got 2.5"
    )
    assert (
        ctl("  quad_nodes: 11\n")
        == "F:12:15: controller.quad_nodes: 11 is not <= 10 (quad_nodes must be an integer in "
        "1..10)"
    )
    assert (
        ctl("  adaptation: {ramp: -1}\n")
        == "F:12:22: controller.adaptation.ramp: -1 is not >= 0 (ramp must be a number >= 0)"
    )
    assert ctl("  kq: yes\n") == "F:12:7: controller.kq: expected a number > 0, got the boolean yes"
    assert ctl("  kq: abc\n").startswith(
        "F:12:7: controller.kq: unknown name 'abc'; no names are allowed here"
    )
    assert (
        ctl("  nonsingular: {eps: 0}\n")
        == "F:12:22: controller.nonsingular.eps: 0 is not > 0 (eps must be a number > 0)"
    )
    assert (
        ctl("  nonsingular: off\n") == "F:12:16: controller.nonsingular: expected {eps: "
        "<number > 0>} or the word none, got the boolean off"
    )


def test_controller_words_and_keys(tmp_path: Path) -> None:
    def ctl(body: str) -> str:
        return error(tmp_path, BASE + "controller:\n" + body)

    assert (
        ctl("  coupling: exakt\n")
        == "F:12:13: controller.coupling: 'exakt' is not one of exact, paper (did you mean "
        "'exact'?)"
    )
    assert (
        ctl("  input: affine\n")
        == "F:12:10: controller.input: 'affine' is not one of auto, extend, invert"
    )
    assert (
        ctl("  nn: {node: 5}\n")
        == "F:12:8: controller.nn.node: unknown key 'node' (did you mean 'nodes'?); valid "
        "keys: nodes, width, centres"
    )
    assert (
        ctl("  nn: {centres: [[0, 0], [1]]}\n")
        == "F:12:26: controller.nn.centres[2]: this centre has 1 coordinates, the first has 2: "
        "all centres need the same number"
    )


def test_simulation_errors(tmp_path: Path) -> None:
    msg = error(tmp_path, BASE + "simulation: {t_final: 0, mode: sampeld}\n")
    assert msg == (
        "F:11:23: simulation.t_final: 0 is not > 0 (t_final must be a number > 0)\n"
        "F:11:32: simulation.mode: 'sampeld' is not one of sampled, continuous (did "
        "you mean 'sampled'?)"
    )


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    text = edit("input: u", "input: 1u", edit("reference: sin(t)", "reference: cos(t"))
    msg = error(tmp_path, text + "controller: {k: 0, robust: sgn}\n")
    lines = msg.splitlines()
    assert len(lines) == 4
    assert lines[0].startswith("F:3:8: input: input name: '1u' is not a valid name")
    assert lines[1] == "F:8:15: reference: unbalanced parenthesis: '(' of cos( is never closed"
    assert lines[2].startswith("F:11:17: controller.k: 0 is not > 1/2")
    assert lines[3].startswith("F:11:28: controller.robust: 'sgn' is not one of tanh, young, sign")


def test_yaml_1_1_exponent_strings_are_numbers(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path, BASE + "controller: {sample_time: 1e-4, u0: -2}\n"))
    assert spec.controller.sample_time == 1e-4 and spec.controller.u0 == -2.0


def test_the_loop_budget_keys_are_read_and_checked():
    """`actuator: {lag, delay}`, `sensors: {resolution, delay}` (docs/spec.md, loop-gain
    budget): read as given (one resolution for every state, or one per state), and a bad value
    is reported at its place."""
    base = spec_text("affine2")
    spec = spec_from_text(
        base + "actuator: {lag: 0.02, delay: 0.004}\nsensors: {resolution: 0.001, delay: 0.001}\n",
        "tiny.yaml",
    )
    assert (spec.actuator.lag, spec.actuator.delay) == (0.02, 0.004)
    assert (spec.sensors.noise, spec.sensors.resolution) == (None, (0.001, 0.001))
    assert spec.sensors.delay == 0.001
    with pytest.raises(SpecError) as info:
        spec_from_text(base + "sensors: {resolution: [0.001, 0]}\n", "tiny.yaml")
    assert "tiny.yaml:" in str(info.value) and "sensors.resolution" in str(info.value)
    # a list of the wrong length names what each entry is: a quantum (the noise's: a sigma)
    with pytest.raises(SpecError) as info:
        spec_from_text(base + "sensors: {resolution: [0.001, 0.001, 0.001]}\n", "tiny.yaml")
    assert re.search(
        r"tiny\.yaml:\d+:\d+: sensors\.resolution: expected one quantum per state \(x1, x2\), "
        r"got 3 values",
        str(info.value),
    ), str(info.value)
    with pytest.raises(SpecError, match="actuator.lag"):
        spec_from_text(base + "actuator: {lag: -1}\n", "tiny.yaml")
