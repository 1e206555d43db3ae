"""The numbers the user docs claim, re-measured: every command or code block of README.md and
docs/*.md that states what it prints or measures is run, and the figure it claims must match.

Each claim quotes the docs verbatim (the test fails when that text changes, so a new number is
re-measured here) and is checked within a stated tolerance: RELATIVE (5 %: the docs print two
or three significant digits) unless the claim says otherwise. The fast claims run one
simulation; the rest are `slow` (the README's results table: 15 closed loops of 20 s; the FMU
master of docs/fmu.md; `verify`'s pointwise bound).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from run_cache import per_run

from fxtgen.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
#: relative tolerance of a claimed figure printed with 2-3 significant digits
RELATIVE = 0.05


def doc(name: str) -> str:
    return (ROOT / name).read_text()


def quoted(name: str, text: str) -> str:
    """``text``, which must appear verbatim in the doc ``name``."""
    assert text in doc(name), f"{name} no longer says {text!r}: re-measure the claim here"
    return text


def number(text: str) -> float:
    """The first number of ``text`` (1.3e-8, 0.0040, 4.59)."""
    return float(re.search(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text).group())


@per_run
def simulated(example: str, *flags: str) -> dict:
    """`fxtgen simulate EXAMPLE FLAGS --json`: the metrics (one run per distinct call in the
    whole run, tests/run_cache.py)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "metrics.json"
        argv = ["-q", "simulate", str(EXAMPLES / f"{example}.yaml"), *flags, "--json", str(out)]
        assert main(argv) == 0
        return json.loads(out.read_text())


def close(measured: float, claimed: float, rel: float = RELATIVE) -> bool:
    return abs(measured - claimed) <= rel * abs(claimed)


def test_paper_example_true_plant_error():
    """README (model error, NN on, [10, 20] s) and docs/fmu.md (simulate's error after 5 s, the
    FMU master's figure) on the paper's example: one true-plant run."""
    m = simulated("paper_example_a")
    row = quoted(
        "README.md",
        "| paper's example A (eq. 69) | 3 | 6.3e-7 | 1.73 s (zeta: 0 s) / 4.59 s "
        "| 0.0255 / 0.030 |",
    )
    nn_on = number(row.split("|")[5])
    assert close(m["max_abs_error_after"]["10"], nn_on), (m["max_abs_error_after"], nn_on)
    claim = quoted("docs/fmu.md", "`fxtgen\nsimulate` reports the same 0.025541")
    assert abs(m["max_abs_error_after"]["5"] - number(claim)) <= 5e-7  # printed to 4 digits


#: README's results table: example label -> spec
RESULTS = {
    "paper's example A (eq. 69)": "paper_example_a",
    "robot link (eq. 75)": "robot_link",
    "non-affine benchmark (extended input)": "nonaffine_benchmark",
    "flexible joint + DC motor (`kb: auto`, mu = 1, `k_rate`: k_5 = 100)": "flexible_joint",
    "three-mass rig (`kb: auto`, mu = 1, k = 10 on steps 4-6)": "three_mass",
}


def results_rows() -> dict[str, list[str]]:
    rows = {}
    for line in doc("README.md").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in RESULTS:
            rows[RESULTS[cells[0]]] = cells
    assert set(rows) == set(RESULTS.values()), "README's results table lost an example"
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("example", list(RESULTS.values()))
def test_readme_results_table(example):
    """Each row's nominal error after 5 s, output settling time, exact bound, and the true
    plant's error on [10, 20] s with the NN on and off (`--no-adaptation`)."""
    cells = results_rows()[example]
    nominal = simulated(example, "--nominal")
    true, off = simulated(example), simulated(example, "--no-adaptation")
    assert close(nominal["max_abs_error_after"]["5"], number(cells[2])), nominal
    settled, bound = (number(part) for part in cells[3].split("/"))
    assert abs(nominal["output_settling_time"] - settled) <= 0.011, nominal  # 2 decimals
    assert close(nominal["settling_bounds"]["exact"], bound, 0.002), nominal
    on_claim, off_claim = (number(part) for part in cells[4].split("/"))
    assert close(true["max_abs_error_after"]["10"], on_claim), true
    assert close(off["max_abs_error_after"]["10"], off_claim), off


@pytest.mark.slow
def test_fmu_master_example(tmp_path):
    """docs/fmu.md: `fxtgen fmu`, then its master (the code block, run as written) prints the
    claimed error (to the 4 digits printed)."""
    pytest.importorskip("fmpy")
    text = doc("docs/fmu.md")
    block = re.search(r"```python\n(.*?def start.*?)```", text, re.S).group(1)
    claim = quoted("docs/fmu.md", "prints `max |x1 - sin t| for t >= 5 s: 0.025541`")
    spec = EXAMPLES / "paper_example_a.yaml"
    assert main(["-q", "fmu", str(spec), "-o", str(tmp_path / "fmus")]) == 0
    (tmp_path / "master.py").write_text(block)
    proc = subprocess.run(
        [sys.executable, "master.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    printed = float(proc.stdout.strip().rsplit(":", 1)[1])
    assert abs(printed - number(claim.rsplit(":", 1)[1])) <= 5e-7, proc.stdout


@pytest.mark.slow
def test_readme_pointwise_bound(tmp_path):
    """README: the C against the reference at 1000 points, <= the claimed bound (and within 10x
    of it: a bound far above what is measured is stale too)."""
    claim = number(
        quoted("README.md", "pointwise <= 1e-15 (mixed absolute/relative) at\n1000 points").split(
            "<="
        )[1]
    )
    out = tmp_path / "v.json"
    main(
        [
            "-q",
            "verify",
            str(EXAMPLES / "paper_example_a.yaml"),
            "--points",
            "1000",
            "--t-final",
            "0.01",
            "--json",
            str(out),
        ]
    )
    row = next(
        r for r in json.loads(out.read_text())["checks"] if r["check"].startswith("pointwise")
    )
    assert claim / 10 <= row["max_error"] <= claim, row


@pytest.mark.slow
def test_getting_started_real_board(tmp_path):
    """docs/getting-started.md, "Declare the loop it will run in": the DC motor's declared
    board (tests/plants/dcpos.yaml) run as a battery case of the same numbers, both laws, and
    the same board against the undeclared build."""
    name = "docs/getting-started.md"
    fxt = quoted(name, "holds the real board with fxt (error after 5 s\n2.1e-4 rad")
    hf = quoted(name, "10.2 mV of u's RMS above 2 Hz")
    blf = quoted(name, "where blf leaves its bound at 0.56 s")
    bare = quoted(name, "without the\ndeclaration: 3.0e-4 rad and 15 mV")
    spec = ROOT / "tests" / "plants" / "dcpos.yaml"

    def board(path, law):
        out = tmp_path / f"{path.stem}.json"
        argv = ["-q", "robustness", str(path), "--law", law, "--no-margin", "--json", str(out)]
        assert main(argv) == 0
        rows = json.loads(out.read_text())["laws"]
        return {law: {r["case"]: r for r in e["rows"]}["real-board"] for law, e in rows.items()}

    rows = board(spec, "both")
    assert close(rows["fxt"]["max_error_late"], number(fxt.split("(error after 5 s")[1]))
    assert close(rows["fxt"]["rms_u_hf_late"], 1e-3 * number(hf))
    assert rows["blf"]["first_fault"]["kind"] == "CONSTRAINT"
    assert abs(rows["blf"]["first_fault"]["t"] - number(blf.split("at ")[1])) <= 0.005
    text = spec.read_text().replace("  lag: 0.01 ", "  # lag: 0.01 ")
    text = text[: text.index("sensors:")] + text[text.index("controller:") :]
    undeclared = tmp_path / "undeclared.yaml"
    undeclared.write_text(text)
    row = board(undeclared, "fxt")["fxt"]
    err, mv = bare.split("declaration: ")[1].split(" rad and ")
    assert close(row["max_error_late"], number(err))
    assert close(row["rms_u_hf_late"], 1e-3 * number(mv), rel=0.1)  # 15 mV: two digits


def hours(text: str) -> str:
    """tests/plants/chiller.yaml with its time in units of 100 s (docs/tuning.md, "a slow
    plant"): every f_i times ts, the reference in t / ts, the sample time and t_final in units."""
    text = text.replace("  eta: 3 ", "  ts: 100\n  eta: 3 ")
    text = text.replace("  T: (UA", "  T: ts*(UA").replace("  Tw: (UA", "  Tw: ts*(UA")
    text = text.replace("sin(0.01*t)", "sin(0.01*ts*t)").replace("t_final: 200", "t_final: 6")
    return text.replace("sample_time: 0.1", "sample_time: 0.001")


@pytest.mark.slow
def test_tuning_slow_plant_in_slower_time_units(tmp_path, capsys):
    """docs/tuning.md, "a slow plant": the chiller in seconds (need above the limit, the
    constraint lost) and in units of 100 s (usable, the need, the error after 5 units, peak)."""
    row = quoted(
        "docs/tuning.md",
        "in seconds a need of 1.66e4 W against 3000 W, constraint lost at 13.2 s; in units of "
        "100 s usable, need 1436 W, error 1.4e-7 K after 500 s, peak 1437 W",
    )
    plant = ROOT / "tests" / "plants" / "chiller.yaml"
    scaled = tmp_path / "chiller_h.yaml"
    scaled.write_text(hours(plant.read_text()))
    figures = [number(part) for part in re.split(r"need of |lost at |need |error |peak ", row)[1:]]
    assert main(["-q", "check", "--no-margin", str(plant)]) == 3
    need = re.search(r"need max \|u\| = (\S+) ", capsys.readouterr().out).group(1)
    assert close(float(need), figures[0])
    out = tmp_path / "s.json"
    assert main(["-q", "simulate", str(plant), "--json", str(out)]) == 1
    m = json.loads(out.read_text())
    assert m["message"].startswith(f"constraint violated at t = {figures[1]:.4f} s"), m["message"]
    assert main(["-q", "check", "--no-margin", str(scaled)]) == 0
    need = re.search(r"need max \|u\| = (\S+) ", capsys.readouterr().out).group(1)
    assert close(float(need), figures[2])
    assert main(["-q", "simulate", str(scaled), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert close(m["max_abs_error_after"]["5"], figures[3]), m["max_abs_error_after"]
    assert close(m["peak_abs_u"], figures[4]), m["peak_abs_u"]


def test_every_printed_claim_is_covered():
    """A doc line saying a command or block `prints` a number is one of the claims above."""
    covered = {"docs/fmu.md": ["0.025541"]}
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        rel = path.relative_to(ROOT).as_posix()
        for m in re.finditer(r"prints `[^`]*\d[^`]*`", path.read_text()):
            assert any(c in m.group() for c in covered.get(rel, [])), (rel, m.group())


def test_cited_source_and_test_files_exist():
    """Every fxtgen/... or tests/... file the user docs point to is there (they went stale when
    the modules moved into packages)."""
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for cited in set(re.findall(r"(?<![\w/.])((?:fxtgen|tests)/[\w/]+\.py)", path.read_text())):
            assert (ROOT / cited).is_file(), f"{path.name} cites {cited}, which does not exist"
