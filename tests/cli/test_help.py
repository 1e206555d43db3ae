"""`fxtgen -h` names every command; a failed simulation ends with the one error prefix."""

from __future__ import annotations

import argparse

from specs import TINY

from fxtgen.cli.main import main, parser


def test_help_lists_every_command(capsys):
    ap = parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    text = " ".join(ap.format_help().split())
    assert len(sub.choices) >= 9
    for name in sub.choices:
        assert name in ap.description, name
        assert any(c.dest == name and c.help for c in sub._choices_actions), name
    assert f"Commands: {', '.join(sub.choices)} (fxtgen COMMAND -h for each)" in text


def test_a_failed_simulation_says_fxtgen_error(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(
        TINY.replace(
            "controller: {kb: 1.5,",
            "plant: {x1: -x1 + 40 + u}\ncontroller: {kb: 0.3, transition: 0,",
        )
    )
    assert main(["-q", "simulate", str(spec), "--engine", "casadi", "--t-final", "0.2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("fxtgen: error: constraint violated at t = "), err
