"""The simulator linked at any sample time (fxtgen.targets.sim_h) against the C built at that h,
and the sample-time margin through it against the margin of the Python loops over the binding
(fxtgen.evaluate.margin: the same bisection, the loop driven trial by trial from Python)."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import pytest
from specs import spec_text

from fxtgen.analysis.analyze import analyze
from fxtgen.derive.law import derive
from fxtgen.evaluate.margin import sample_time_margin
from fxtgen.spec.load import spec_from_text
from fxtgen.targets.sim import Engine
from fxtgen.targets.sim_h import SampleTimes


@cache
def case():
    """scalar1 with stiff gains at h = 20 ms: the margin lies inside the searched range."""
    text = spec_text("scalar1", t_final=2.0, k=20, kp=10, kq=10, sample_time=0.02)
    spec = spec_from_text(text, "m.yaml")
    return spec, derive(analyze(spec).chain)


@pytest.mark.parametrize("h", [0.02, 0.0137, 0.051])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_linked_at_h_is_the_c_built_at_h(h):
    """Every metric bit for bit as the simulator compiled at h (h 0.051: a fault), both
    models; two sample times in one process do not share their constant."""
    spec, law = case()
    loops = SampleTimes(law, spec, "m.yaml")
    built = Engine.build(replace(law, chain=replace(law.chain, sample_time=h)), spec, "m.yaml")
    for model in ("nominal", "true"):
        sc = loops.scenarios(2, model)
        sc["substeps"] = [1, 3]
        other = loops.run(0.5 * h, sc)
        ours, theirs = loops.run(h, sc), built.run(sc)
        assert ours.tobytes() == theirs.tobytes(), (h, model, ours, theirs)
        assert other.tobytes() != ours.tobytes()


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_margin_in_c_agrees_with_the_binding_loops():
    """The whole bisection: the same trials and verdicts, the same fault at the same time (the
    Python loop also names the step), the same bracket."""
    spec, law = case()
    python = sample_time_margin(law, "m.yaml")
    c = sample_time_margin(law, "m.yaml", loops=SampleTimes(law, spec, "m.yaml"))
    assert python["stable"] is not None and python["unstable"] is not None
    assert {k: v for k, v in c.items() if k != "trials"} == {
        k: v for k, v in python.items() if k != "trials"
    }

    def verdicts(m):
        return [(r["h"], r["stable"], r["why"].split(" (")[0]) for r in m["trials"]]

    assert verdicts(c) == verdicts(python)
    assert sum(not r["stable"] for r in c["trials"]) >= 2


def test_linked_libraries_come_from_the_simulator_cache(tmp_path, monkeypatch):
    """A second SampleTimes of the same law (a second `check`) loads every h from the cache,
    compiling and linking nothing, with the same metrics; each h is its own verified entry."""
    import fxtgen.targets.sim_h as sim_h

    monkeypatch.setenv("FXTGEN_SIM_CACHE", str(tmp_path / "cache"))
    spec, law = case()
    first = SampleTimes(law, spec, "m.yaml")
    sc = first.scenarios(1, "nominal")
    runs = {h: first.run(h, sc).tobytes() for h in (0.02, 0.04)}
    assert len(list((tmp_path / "cache").iterdir())) == 2

    def refuse(*_args):
        raise AssertionError("compiled or linked although the cache holds the library")

    monkeypatch.setattr(sim_h, "compile_sim", refuse)
    second = SampleTimes(law, spec, "m.yaml")
    assert {h: second.run(h, sc).tobytes() for h in runs} == runs
    assert runs[0.02] != runs[0.04]
