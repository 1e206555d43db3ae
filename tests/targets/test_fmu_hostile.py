"""The FMUs against a hostile FMI 2.0 / FMI 3.0 master (templates/fmu/, docs/fmu.md "Refused
calls"): a NULL or foreign component, another FMU's or a made-up FMU state, corrupt serialized
states, calls out of the FMI state machine, communication points that go backwards or are NaN,
a plant step of 1e9 h; FMI 3 also value counts that do not match, NULL result pointers of
fmi3DoStep, event mode and model exchange. Every such call returns an error, and nothing is
read or written out of bounds: the FMUs and the master (tests/targets/fmi_attack.c) are built
with AddressSanitizer and UBSan, and the master allocates with calloc/free, which ASan
intercepts (FMPy's default allocator looks calloc up inside libc, past ASan); FMI 3 FMUs
allocate with calloc themselves."""

from __future__ import annotations

import subprocess
import zipfile
from pathlib import Path

import fmpy
import pytest
from fmpy import read_model_description
from toolchain import SANITIZE, fmu_build, sanitizer_libs

from fxtgen.pipeline import prepare
from fxtgen.targets.fmu import STANDARDS, export

pytestmark = pytest.mark.slow  # a hostile C master under ASan/UBSan

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "robot_link.yaml"
DRIVER = Path(__file__).with_name("fmi_attack.c")
OK, ERROR = 0, 3

#: The status every call of the driver must return (fmi2OK 0, fmi2Error 3), or a flag (1 = yes).
EXPECTED = {
    **{
        f"null_{w}": ERROR
        for w in (
            "setup",
            "enter",
            "exit",
            "terminate",
            "reset",
            "get_real",
            "set_real",
            "get_integer",
            "do_step",
            "get_state",
            "set_state",
            "free_state",
            "debug",
            "real_status",
            "cancel",
            "plant_do_step",
            "values",
            "state_pointer",
            "size_pointer",
        )
    },
    "plant_component_to_ctrl_get_real": ERROR,
    "plant_component_to_ctrl_do_step": ERROR,
    "plant_get_state": OK,
    "ctrl_set_plant_state": ERROR,
    "ctrl_get_into_plant_state": ERROR,
    "ctrl_size_of_plant_state": ERROR,
    "ctrl_free_plant_state": ERROR,
    "plant_free_state": OK,
    "ctrl_get_state": OK,
    "ctrl_size": OK,
    "ctrl_serialize": OK,
    "ctrl_deserialize_good": OK,
    "ctrl_set_deserialized": OK,
    "ctrl_get_real_after_restore": OK,
    "u_after_restore_finite": 1,
    "ctrl_flip_checked": 1,
    "ctrl_deserialize_garbage": ERROR,
    "ctrl_get_real_after_garbage": OK,
    "u_after_garbage_finite": 1,
    "plant_get_state2": OK,
    "plant_size": OK,
    "plant_serialize": OK,
    "ctrl_deserialize_plant_blob": ERROR,
    "ctrl_deserialize_into_plant_state": ERROR,
    "plant_free_state2": OK,
    "ctrl_free_state": OK,
    "ctrl_free_state2": OK,
    "setup_mid_run": ERROR,
    "enter_mid_run": ERROR,
    "ctrl_step": OK,
    "plant_step": OK,
    "plant_step_backwards": ERROR,
    "plant_step_nan_point": ERROR,
    "plant_step_1e9h": ERROR,
    "plant_step_nan_size": ERROR,
    "plant_step_on": OK,
    "ctrl_terminate": OK,
    "set_real_after_terminate": ERROR,
    "do_step_after_terminate": ERROR,
    "terminate_twice": ERROR,
    "ctrl_reset": OK,
    "exit_without_enter": ERROR,
    "terminate_before_init": ERROR,
    "fresh_exit_without_enter": ERROR,
    "fresh_setup_nan": ERROR,
    "ctrl_get_state_left": OK,
    "wrong_guid_refused": 1,
}
#: FMI 3 only: the calls FMI 2 has no counterpart of.
EXPECTED_FMI3 = {
    "values_count_mismatch": ERROR,
    "set_values_count_mismatch": ERROR,
    "do_step_null_results": ERROR,
    "model_exchange_refused": 1,
    "event_mode_refused": 1,
}


@pytest.fixture(scope="module", params=sorted(STANDARDS))
def attack_run(tmp_path_factory, request) -> tuple[dict[str, int], str, str]:
    """(status per call, stderr, FMI version) of the driver against both FMUs of the robot
    link."""
    sanitizer_libs()
    fmi = request.param
    tmp = tmp_path_factory.mktemp("hostile")
    law = prepare(str(EXAMPLE)).law
    include = Path(fmpy.__file__).parent / "c-code"
    args = []
    fmus = export(law, tmp / "fmus", EXAMPLE.name, standards=(STANDARDS[fmi],))
    for fmu in fmus:
        out = tmp / fmu.stem
        with zipfile.ZipFile(fmu) as z:
            z.extractall(out)
        lib = out / "asan.so"
        subprocess.run(fmu_build(out, lib, SANITIZE), check=True, capture_output=True)
        args += [str(lib), read_model_description(str(fmu)).guid]
    ctrl_md = read_model_description(str(fmus[0]))
    vr_u = next(v.valueReference for v in ctrl_md.modelVariables if v.name == law.chain.input)
    driver = tmp / "fmi_attack"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            f"-DFMI_VERSION={fmi}",
            *SANITIZE,
            f"-I{include}",
            str(DRIVER),
            "-o",
            str(driver),
            "-ldl",
            "-lm",
        ],
        check=True,
        capture_output=True,
    )
    proc = subprocess.run(
        [str(driver), *args, repr(law.chain.sample_time), str(vr_u)],
        capture_output=True,
        text=True,
        timeout=120,
        env={
            "ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1",
            "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
            "PATH": "/usr/bin:/bin",
        },
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("done"), proc.stderr[-3000:]
    results = dict(line.rsplit(" ", 1) for line in proc.stdout.splitlines()[:-1])
    return {k: int(v) for k, v in results.items()}, proc.stderr, fmi


def test_every_hostile_call_refused_without_a_memory_error(attack_run):
    results, stderr, fmi = attack_run
    assert "AddressSanitizer" not in stderr and "runtime error" not in stderr
    assert "LeakSanitizer" not in stderr  # states left to an instance are freed with it
    assert results == {**EXPECTED, **(EXPECTED_FMI3 if fmi == "3" else {})}
