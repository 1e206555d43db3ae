"""Embedding the generated C: the header from C++ (extern "C", linked with g++), the header's
contract text (state order, reference, time, Newton bound, the build's stack measurement)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

import fxtgen
from fxtgen.cli import main

pytestmark = pytest.mark.slow  # g++ and CMake builds of the generated code

ROOT = Path(__file__).resolve().parents[2]
ROBOT = ROOT / "examples" / "robot_link.yaml"

CPP = r"""
#include "robot_link.h"
#include <cstdio>
int main() {
    robot_link_state st;
    robot_link_init(&st);
    robot_link_real x[ROBOT_LINK_NX] = {0.0, 0.0};
    x[0] = 0.01;   /* x1 */
    x[1] = -0.02;  /* x2 */
    robot_link_real u = 0.0;
    int status = 0;
    for (int k = 0; k < 3; ++k) {
        status = robot_link_step(&st, k * ROBOT_LINK_SAMPLE_TIME, x, &u);
    }
    std::printf("%d %.17g\n", status, u);
    return status;
}
"""


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("embed")
    assert main(["build", str(ROBOT), "-o", str(out)]) == 0
    return out / "robot_link"


def _link_cpp(d: Path, header: str, work: Path) -> subprocess.CompletedProcess:
    for tool in ("gcc", "g++"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed (Debian: apt-get install g++)")
    work.mkdir()
    (work / "robot_link.h").write_text(header)
    shutil.copy(d / "robot_link.c", work)
    subprocess.run(
        ["gcc", "-std=c99", "-O2", "-c", "robot_link.c", "-o", "robot_link.o"], cwd=work, check=True
    )
    (work / "main.cpp").write_text(CPP)
    return subprocess.run(
        [
            "g++",
            "-std=c++11",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "main.cpp",
            "robot_link.o",
            "-lm",
            "-o",
            "main",
        ],
        cwd=work,
        capture_output=True,
        text=True,
    )


def test_cpp_links_and_agrees_with_the_binding(build, tmp_path):
    header = (build / "robot_link.h").read_text()
    proc = _link_cpp(build, header, tmp_path / "ok")
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(tmp_path / "ok" / "main")], capture_output=True, text=True)
    status, u = run.stdout.split()
    c = fxtgen.load(build).Controller()
    for k in range(3):
        expect = c.step(k * 0.001, [0.01, -0.02])
    assert int(status) == c.status == 0 and float(u) == expect
    # without the guards g++ mangles the names and the link fails: the test can fail
    bare = re.sub(r'#ifdef __cplusplus\n(extern "C" \{|\})\n#endif\n', "", header)
    assert bare != header
    proc = _link_cpp(build, bare, tmp_path / "bare")
    assert proc.returncode != 0 and "undefined reference" in proc.stderr


def test_header_contract(build, tmp_path, monkeypatch):
    h = (build / "robot_link.h").read_text()
    assert "x[0] = x1, x[1] = x2" in h
    assert "y_d(t) = (0.1 * sin(t))" in h and "absolute time in seconds from 0" in h
    assert "exactly once every" in h and "Newton: none" in h
    m = re.search(r"Stack: (\d+) bytes for the deepest call chain of robot_link_step", h)
    assert m and 64 <= int(m.group(1)) < 65536, h
    # the build's own measurement: the same analysis on a fresh -fstack-usage compile
    from fxtgen.codegen.stack import static_stack

    work = tmp_path / "su"
    work.mkdir()
    for f in ("robot_link.c", "robot_link.h"):
        shutil.copy(build / f, work)
    subprocess.run(
        ["cc", "-std=c99", "-O2", "-fstack-usage", "-fcallgraph-info=su", "-c", "robot_link.c"],
        cwd=work,
        check=True,
    )
    assert static_stack(work / "robot_link.su", work / "robot_link.ci", "robot_link_step")[
        "bytes"
    ] == int(m.group(1))
    # a compiler without GCC's stack options: the build goes on and the header says so
    if shutil.which("clang"):
        monkeypatch.setenv("CC", "clang")
        assert main(["build", str(ROBOT), "-o", str(tmp_path / "clang")]) == 0
        monkeypatch.delenv("CC")
        assert (
            "Stack: not measured: clang "
            in (tmp_path / "clang" / "robot_link" / "robot_link.h").read_text()
        )
    # --no-compile builds do not measure and say so
    assert main(["build", str(ROBOT), "-o", str(tmp_path / "nc"), "--no-compile"]) == 0
    assert (
        "Stack: not measured (built with --no-compile)"
        in (tmp_path / "nc" / "robot_link" / "robot_link.h").read_text()
    )


MAIN_C = r"""
#include <stdio.h>
#include "robot_link.h"
int main(void) {
    robot_link_state st;
    robot_link_real x[ROBOT_LINK_NX] = {0.01, -0.02};
    robot_link_real u = 0.0;
    int k, status = robot_link_init(&st);
    for (k = 0; k < 3; ++k) {
        status = robot_link_step(&st, k * ROBOT_LINK_SAMPLE_TIME, x, &u);
    }
    printf("%d %.17g\n", status, u);
    return status;
}
"""


def _cmake(*args: str, cwd: Path) -> None:
    proc = subprocess.run(["cmake", *args], cwd=cwd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_cmake_install_and_find_package(build, tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed (Debian: apt-get install cmake)")
    prefix = tmp_path / "prefix"
    _cmake("-S", str(build), "-B", "b", f"-DCMAKE_INSTALL_PREFIX={prefix}", cwd=tmp_path)
    _cmake("--build", "b", cwd=tmp_path)
    _cmake("--install", "b", cwd=tmp_path)
    assert (prefix / "include" / "robot_link.h").is_file()
    assert list(prefix.rglob("robot_linkConfig.cmake")) and list(prefix.rglob("librobot_link.a"))
    c = fxtgen.load(build).Controller()
    for k in range(3):
        expect = c.step(k * 0.001, [0.01, -0.02])
    for how, line in (
        ("find_package", "find_package(robot_link REQUIRED)"),
        ("add_subdirectory", f'add_subdirectory("{build}" robot_link)'),
    ):
        app = tmp_path / how
        app.mkdir()
        (app / "main.c").write_text(MAIN_C)
        (app / "CMakeLists.txt").write_text(
            "cmake_minimum_required(VERSION 3.13)\nproject(app C)\n" + line + "\n"
            "add_executable(app main.c)\ntarget_link_libraries(app PRIVATE fxtgen::robot_link)\n"
        )
        _cmake("-S", ".", "-B", "b", f"-DCMAKE_PREFIX_PATH={prefix}", cwd=app)
        _cmake("--build", "b", cwd=app)
        run = subprocess.run([str(app / "b" / "app")], capture_output=True, text=True)
        status, u = run.stdout.split()
        assert int(status) == 0 and float(u) == expect, (how, run.stdout)
    # a firmware project that add_subdirectory()s the build installs nothing of it by default
    sub = (tmp_path / "add_subdirectory" / "b" / "robot_link" / "cmake_install.cmake").read_text()
    assert (
        "librobot_link.a" not in sub
        and "librobot_link.a" in (tmp_path / "b" / "cmake_install.cmake").read_text()
    )
