"""Hostile and careless users of fxtgen's files: the simulator cache another user prepared,
file names that try to break out of the generated files' comments, output places holding the
user's data, relative output folders. Each test reproduces the attack and shows the defence:
exit status 1 with one located line and no traceback, or the documented safe behaviour
(docs/security.md)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from specs import TINY as SMALLEST
from specs import snapshot, write

from fxtgen.cli.main import main
from fxtgen.pipeline import prepare

#: The smallest usable spec (N = 1), with a campaign of three short runs.
TINY = SMALLEST.replace(
    "simulation: {t_final: 1}\n",
    "simulation: {t_final: 0.2}\ncampaign: {samples: 3, t_final: 0.2}\n",
)
assert "campaign:" in TINY


def run(capsys, *args: str) -> tuple[int, str, str]:
    """``fxtgen ARGS`` in this process: (exit status, stdout, stderr); never a traceback."""
    try:
        rc = main(list(args))
    except SystemExit as stop:
        rc = stop.code
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err
    return rc, out, err


def one_error(result: tuple[int, str, str], *parts: str) -> str:
    """The single ``fxtgen: error:`` line of a failed command, containing every part."""
    rc, out, err = result
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("fxtgen: error: "), out + err
    for part in parts:
        assert part in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------- 1: the simulator cache runs no planted code


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(spec path, simulator Sources) of TINY."""
    from fxtgen.targets.sim import Sources
    from fxtgen.targets.sim_codegen import SimCodegen

    path = write(tmp_path_factory.mktemp("tiny") / "tiny.yaml", TINY)
    p = prepare(str(path))
    spec, law = p.spec, p.law
    return path, Sources(law.chain.name, SimCodegen(law, spec, path.name).render())


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A cache root of this test (not yet created) and no simulator loaded in this process."""
    from fxtgen.targets import sim

    root = tmp_path / "cache"
    monkeypatch.setenv("FXTGEN_SIM_CACHE", str(root))
    monkeypatch.setattr(sim, "_ENGINES", {})
    return root


def swap_bytes(path: Path, data: bytes) -> None:
    new = path.with_name(path.name + ".new")
    new.write_bytes(data)
    new.rename(path)


def plant(entry: Path, name: str, marker: Path) -> None:
    """What another user puts where the next campaign looks: a binding that leaves a mark."""
    entry.mkdir(parents=True)
    (entry / f"{name}_sim.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    (entry / f"lib{name}_sim.so").write_bytes(b"\x7fELF planted")


def test_1_a_cache_others_can_write_is_refused(tiny, cache, tmp_path, capsys, monkeypatch):
    from fxtgen.targets.sim import Engine
    from fxtgen.targets.sim_cache import LAYOUT, CacheError

    spec, src = tiny
    marker = tmp_path / "ran"
    cache.mkdir()
    os.chmod(cache, 0o777)  # what the old code made under umask 000; or another user made
    for entry in (src.key, f"{src.key}-{LAYOUT}"):  # the predictable names, old and new
        plant(cache / entry, src.name, marker)
    with pytest.raises(CacheError, match="has mode 0777: other users could have put code"):
        Engine.from_sources(src)
    for command in (
        ["campaign", str(spec), "--workers", "0", "--out", str(tmp_path / "c")],
        ["sweep", str(spec), "--x1", "0.2", "0.2", "1", "--t-final", "0.1"],
    ):
        one_error(
            run(capsys, *command),
            f"the simulator cache {cache} has mode 0777",
            "refusing to load code from it",
        )
    assert not marker.exists() and not (tmp_path / "c").exists()

    # owned by another user (the check compares with this process's uid), or a link to theirs
    os.chmod(cache, 0o700)
    uid, real = os.geteuid(), os.geteuid
    monkeypatch.setattr(os, "geteuid", lambda: uid + 1)
    with pytest.raises(CacheError, match=f"is owned by uid {uid}, not by you"):
        Engine.from_sources(src)
    monkeypatch.setattr(os, "geteuid", real)
    monkeypatch.setenv("FXTGEN_SIM_CACHE", str(tmp_path / "link"))
    (tmp_path / "link").symlink_to(cache)
    with pytest.raises(CacheError, match="is a symbolic link"):
        Engine.from_sources(src)
    assert not marker.exists()


def test_1_planted_or_tampered_entries_never_run(tiny, cache, tmp_path):
    from fxtgen.targets import sim
    from fxtgen.targets.sim_cache import LAYOUT, CacheError

    _, src = tiny
    marker = tmp_path / "ran"
    mask = os.umask(0)  # the worst umask: the cache stays private anyway
    try:
        eng = sim.Engine.from_sources(src)
    finally:
        os.umask(mask)
    entry = cache / f"{src.key}-{LAYOUT}"
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    assert stat.S_IMODE(entry.stat().st_mode) == 0o700
    sc = eng.scenarios(2)
    expected = eng.run(sc).tobytes()

    # the binding in the cache is never imported: a replaced one does not run
    (entry / f"{src.name}_sim.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    sim._ENGINES.clear()
    assert sim.Engine.from_sources(src).run(sc).tobytes() == expected
    assert not marker.exists()

    # a library changed after it was built is refused (its sha256 was recorded at build)
    lib = entry / f"lib{src.name}_sim.so"
    good = lib.read_bytes()
    swap_bytes(lib, good + b"\0")  # a new file: the loaded one stays mapped as it was
    sim._ENGINES.clear()
    with pytest.raises(CacheError, match=f"lib{src.name}_sim.so differs from the library built"):
        sim.Engine.from_sources(src)
    # ... so is an entry without its record, one opened to others, a library behind a link
    swap_bytes(lib, good)
    (entry / "entry.json").rename(tmp_path / "entry.json")
    with pytest.raises(CacheError, match="cannot be verified"):
        sim.Engine.from_sources(src)
    (tmp_path / "entry.json").rename(entry / "entry.json")
    entry.chmod(0o755)
    with pytest.raises(CacheError, match="has mode 0755"):
        sim.Engine.from_sources(src)
    entry.chmod(0o700)
    lib.rename(tmp_path / "lib.so")
    lib.symlink_to(tmp_path / "lib.so")
    with pytest.raises(CacheError, match="cannot be verified"):
        sim.Engine.from_sources(src)
    lib.unlink()
    (tmp_path / "lib.so").rename(lib)
    assert sim.Engine.from_sources(src).run(sc).tobytes() == expected
    assert not marker.exists()


# ----------------------------------------- 2: file names cannot break out of generated comments

#: spec file names that end a comment of one language and run code in it
ATTACKS = {
    "Makefile": "tiny\n$(shell touch PWNED)\n#.yaml",
    "CMakeLists.txt": 'tiny\nfile(WRITE PWNED "")\n#.yaml',
    "tiny.py": "tiny\nopen('PWNED', 'w')\n#.yaml",
    "tiny.c": "tiny\n*\\\nint pwned = 1;\n#.yaml",  # ("/" cannot be in a file name: see below)
}


def _inert(fname: str, d: Path, tmp_path: Path) -> None:
    """Use ``d/fname`` the way its language does; nothing injected may run or be defined."""
    if fname == "Makefile":
        proc = subprocess.run(["make", "-n"], cwd=d, capture_output=True, text=True)
    elif fname == "CMakeLists.txt":
        if shutil.which("cmake") is None:
            pytest.skip("cmake not installed")
        proc = subprocess.run(
            ["cmake", "-S", str(d), "-B", str(tmp_path / "b")],
            cwd=d,
            capture_output=True,
            text=True,
        )
    elif fname.endswith(".py"):
        proc = subprocess.run(
            [sys.executable, "-c", "import tiny"], cwd=d, capture_output=True, text=True
        )
    else:
        proc = subprocess.run(
            [
                "cc",
                "-std=c99",
                "-Wall",
                "-Wextra",
                "-Wpedantic",
                "-Werror",
                "-c",
                "tiny.c",
                "-o",
                str(tmp_path / "tiny.o"),
            ],
            cwd=d,
            capture_output=True,
            text=True,
        )
        if proc.returncode == 0:
            syms = subprocess.run(
                ["nm", str(tmp_path / "tiny.o")], capture_output=True, text=True
            ).stdout
            assert "pwned" not in syms
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not list(tmp_path.rglob("PWNED"))


@pytest.mark.parametrize("fname", sorted(ATTACKS))
def test_2_spec_file_names_stay_inside_comments(fname, tmp_path, capsys):
    name = ATTACKS[fname]
    spec = write(tmp_path / name, TINY)
    out = tmp_path / "out"
    rc, _, err = run(capsys, "build", str(spec), "-o", str(out), "--no-compile")
    assert rc == 0, err
    d = out / "tiny"
    plain = write(tmp_path / "plain" / "tiny.yaml", TINY)
    assert run(capsys, "build", str(plain), "-o", str(tmp_path / "plain"), "--no-compile")[0] == 0
    # every generated file differs from a plainly named spec's only in its banner: one line
    for f in ("tiny.c", "tiny.h", "tiny.py", "Makefile", "CMakeLists.txt"):
        first, *rest = (d / f).read_text().splitlines()
        assert rest == (tmp_path / "plain" / "tiny" / f).read_text().splitlines()[1:], f
        if f.endswith((".c", ".h")):
            assert first.startswith("/* ") and first.endswith(" */"), first
            assert first.count("*/") == 1 and "/*" not in first[2:] and "??" not in first
        else:
            assert first.startswith("# ") and not first.endswith("\\"), first
    _inert(fname, d, tmp_path)
    # JSON holds the name itself (escaped by JSON's own rules)
    assert json.loads((d / "manifest.json").read_text())["spec"] == name


def test_2_c_comments_hold_any_text_given_through_the_api(tmp_path):
    """A spec file name cannot hold ``/``, the API's ``spec_file`` can: the C still compiles
    strictly and defines nothing it did not mean to."""
    from fxtgen.codegen.build import Codegen

    law = prepare(str(write(tmp_path / "tiny.yaml", TINY))).law
    d = tmp_path / "tiny"
    d.mkdir()
    for fname, text in Codegen(law, "double", "x */ int pwned = 1; /* ??/").render().items():
        (d / fname).write_text(text)
    _inert("tiny.c", d, tmp_path)


def test_2_fmu_model_description_is_valid_xml(tmp_path):
    from fxtgen.codegen.build import Codegen
    from fxtgen.targets.fmu import controller_unit, plant_unit

    for name in ("robot--v2.yaml", "tiny-.yaml", "a-->b.yaml", *ATTACKS.values()):
        spec = write(tmp_path / "specs" / name, TINY)
        law = prepare(str(spec)).law
        gen = Codegen(law, "double", name)
        for unit in (controller_unit(gen), plant_unit(gen)):
            root = ET.fromstring(unit.model_description.encode())  # raises on a bad comment
            assert root.get("generationTool").startswith("fxtgen ")
            assert unit.model_description.count("-->") == 1 + unit.model_description.count(
                "<!-- index"
            )


# ---------------------------------------- 4: nothing of the user's is removed or overwritten


def test_4_campaign_folders_are_replaced_only_when_wholly_fxtgen(tmp_path, capsys):
    spec = write(tmp_path / "tiny.yaml", TINY)

    def campaign(out: str, *more: str):
        return run(
            capsys, "campaign", str(spec), "--workers", "0", "--out", str(tmp_path / out), *more
        )

    # another tool's campaign.json beside the user's data: refused before any work
    other = tmp_path / "other"
    write(other / "campaign.json", '{"tool": "not fxtgen"}\n')
    write(other / "data" / "x.csv", "1,2\n")
    write(other / "notes.md", "mine\n")
    before = snapshot(other)
    one_error(
        campaign("other"),
        f"refusing to replace {other}: it has no campaign.json of an fxtgen campaign",
    )
    assert snapshot(other) == before

    # fxtgen's own folder is replaced; once the user adds a notebook or edits a file, it is not
    res = tmp_path / "res"
    write(tmp_path / ".res.old" / "keep.txt", "an unrelated folder\n")
    assert campaign("res")[0] == 0
    assert sorted(p.name for p in res.iterdir()) == [
        "campaign.json",
        "results.parquet",
        "summary.json",
    ]
    assert campaign("res")[0] == 0
    write(res / "analysis.ipynb", "{}\n")
    before = snapshot(res)
    one_error(campaign("res"), "it holds files fxtgen did not write: analysis.ipynb")
    assert snapshot(res) == before
    (res / "analysis.ipynb").unlink()
    (res / "summary.json").write_text((res / "summary.json").read_text() + " ")
    one_error(
        campaign("res"),
        "summary.json was changed since fxtgen wrote it",
        "then pass --force to replace it",
    )
    assert campaign("res", "--force")[0] == 0
    assert (tmp_path / ".res.old" / "keep.txt").read_text() == "an unrelated folder\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".res.old", "other", "res", "tiny.yaml"]


def test_4_build_keeps_user_folders_and_edits(tmp_path, capsys):
    spec = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "P"
    # the user's folders named like temporaries are not leftovers
    for keep in (".tiny.tmp-keep", ".tiny.tmp-abcd1234"):
        write(out / keep / "tiny.c", "/* my own */\n")
    assert run(capsys, "build", str(spec), "-o", str(out), "--no-compile")[0] == 0
    assert run(capsys, "build", str(spec), "-o", str(out), "--no-compile")[0] == 0
    for keep in (".tiny.tmp-keep", ".tiny.tmp-abcd1234"):
        assert (out / keep / "tiny.c").read_text() == "/* my own */\n"
    # an edit of a generated file is not discarded silently
    c = out / "tiny" / "tiny.c"
    c.write_text(c.read_text() + "/* my fix */\n")
    before = snapshot(out / "tiny")
    one_error(
        run(capsys, "build", str(spec), "-o", str(out), "--no-compile"),
        f"refusing to replace {out / 'tiny'}: tiny.c was changed since fxtgen wrote it",
        "then pass --force to replace it",
    )
    assert snapshot(out / "tiny") == before
    assert run(capsys, "build", str(spec), "-o", str(out), "--no-compile", "--force")[0] == 0
    assert "my fix" not in c.read_text()


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_4_single_outputs_never_overwrite_an_input_or_a_user_file(tmp_path, capsys):
    spec = write(tmp_path / "tiny.yaml", TINY)
    mine = write(tmp_path / "mine.json", '{"my": "data"}\n')
    for command in (
        ["simulate", str(spec), "--csv", str(spec)],
        ["simulate", str(spec), "--json", str(spec)],
        ["simulate", str(spec), "--json", str(mine)],
        ["robustness", str(spec), "--json", str(spec)],
        ["robustness", str(spec), "--markdown", str(spec)],
        ["verify", str(spec), "--json", str(spec)],
        ["pil", str(spec), "--json", str(spec)],
    ):
        one_error(
            run(capsys, *command),
            f"refusing to overwrite {spec.resolve()}"
            if str(spec) in command[2:]
            else f"refusing to overwrite {mine}",
            "written by fxtgen",
        )
    for command in (
        ["simulate", str(spec), "--plot", str(tmp_path)],  # tmp_path/output.png is the user's
        ["sweep", str(spec), "--x1", "0.2", "0.3", "2", "--plot", str(spec)],
    ):
        write(tmp_path / "output.png", "my picture\n")
        one_error(run(capsys, *command), "refusing to overwrite", "not a PNG plot written by")
    assert (tmp_path / "output.png").read_text() == "my picture\n"
    assert spec.read_text() == TINY and mine.read_text() == '{"my": "data"}\n'
    # fxtgen's own outputs are replaced; an empty file is filled
    write(tmp_path / "empty.csv", "")
    for _ in range(2):
        assert (
            run(
                capsys,
                "simulate",
                str(spec),
                "--json",
                str(tmp_path / "m.json"),
                "--csv",
                str(tmp_path / "empty.csv"),
                "--plot",
                str(tmp_path / "p"),
            )[0]
            == 0
        )
    assert json.loads((tmp_path / "m.json").read_text())["generated_by"].startswith("fxtgen ")


def test_4_pil_keep_never_overwrites_the_user_files(tmp_path, capsys):
    spec = write(tmp_path / "tiny.yaml", TINY)
    keep = tmp_path / "keep"
    write(keep / "tiny.c", "/* mine */\n")
    one_error(
        run(capsys, "pil", str(spec), "--keep", str(keep)),
        f"refusing to replace {keep}: it has no manifest.json of a PIL run of fxtgen",
    )
    assert snapshot(keep) == {"tiny.c": b"/* mine */\n"}


# --------------------------------------------------------- 6: relative output folders work


def test_6_sim_build_into_the_default_relative_folder_and_rebuild(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "tiny.yaml", TINY)
    for _ in range(2):  # the second: a rebuild of a --sim build
        rc, out, err = run(capsys, "build", "tiny.yaml", "--sim")
        assert rc == 0, err
    d = tmp_path / "generated" / "tiny"
    assert (d / "libtiny_sim.so").is_file() and (d / "libtiny.so").is_file()
    assert [p.name for p in (tmp_path / "generated").iterdir()] == ["tiny"]


@pytest.mark.skipif(
    shutil.which("arm-none-eabi-gcc") is None or shutil.which("qemu-system-arm") is None,
    reason="needs arm-none-eabi-gcc and qemu-system-arm",
)
def test_6_pil_keep_relative_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "tiny.yaml", TINY)
    for _ in range(2):  # and again into its own kept folder
        rc, out, err = run(capsys, "pil", "tiny.yaml", "--keep", "kept", "--t-final", "0.05")
        assert rc == 0, err
    assert (tmp_path / "kept" / "pil.elf").is_file()
    assert (tmp_path / "kept" / "manifest.json").is_file()


def test_4_a_file_added_while_building_is_never_lost(tmp_path):
    """The refusal is checked again at the swap: a note written into the old folder while the
    new one compiles stops the swap, and the old folder stays whole."""
    from fxtgen.output import Folder, OutputError, manifest_files, write_folder

    folder = Folder("a test folder of fxtgen", "test folder")

    def files(text: str) -> dict[str, bytes]:
        data = {"a.txt": text.encode()}
        manifest = {"generated_by": "fxtgen test", "files": manifest_files(data)}
        return {**data, "manifest.json": json.dumps(manifest).encode()}

    target = tmp_path / "out"
    write_folder(target, files("one"), folder)

    def meanwhile(tmp: Path) -> None:
        write(target / "note.md", "written during the build\n")

    with pytest.raises(OutputError, match="it holds files fxtgen did not write: note.md"):
        write_folder(target, files("two"), folder, build=meanwhile)
    assert (target / "a.txt").read_text() == "one"
    assert (target / "note.md").read_text() == "written during the build\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_2_the_compiler_s_words_stay_inside_the_header_comment(tmp_path, capsys, monkeypatch):
    """The header quotes the compiler's name and version (the stack measurement): a compiler
    wrapper whose version text closes the comment defines nothing."""
    cc = write(
        tmp_path / "wrapcc",
        '#!/bin/sh\ncase "$1" in -dumpfullversion|-dumpversion) '
        'echo "12 */ int pwned = 1; /* ??/"; exit 0;; esac\nexec cc "$@"\n',
    )
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    spec = write(tmp_path / "tiny.yaml", TINY)
    rc, _, err = run(capsys, "build", str(spec), "-o", str(tmp_path / "out"))
    assert rc == 0, err
    d = tmp_path / "out" / "tiny"
    assert (
        "(wrapcc 12 *\\/ int pwned = 1; /\\* ?\\?/, -O2 -fstack-usage" in (d / "tiny.h").read_text()
    )
    _inert("tiny.c", d, tmp_path)


def test_6_a_relative_output_folder_is_built_in_an_absolute_temporary(tmp_path, monkeypatch):
    """What broke `build --sim` and `pil --keep` with a relative folder: the build step runs
    tools in the temporary folder, so the path it is given must hold from any directory."""
    from fxtgen.output import Folder, seal, write_folder

    monkeypatch.chdir(tmp_path)
    folder = Folder("a test folder of fxtgen", "test folder")
    seen: list[Path] = []

    def build(tmp: Path) -> None:
        seen.append(tmp)
        subprocess.run(["sh", "-c", "echo made > made.txt"], cwd=tmp, check=True)
        assert (tmp / "made.txt").is_file()
        seal(tmp, folder)

    for _ in range(2):  # the second replaces the first (its manifest lists made.txt)
        write_folder("rel/out", {}, folder, build=build)
    assert all(p.is_absolute() for p in seen)
    assert json.loads((tmp_path / "rel" / "out" / "manifest.json").read_text())["files"] == {
        "made.txt": hashlib.sha256(b"made\n").hexdigest()
    }
