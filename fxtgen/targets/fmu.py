"""FMI 2.0 co-simulation FMUs of a controller and of its true plant (`fxtgen fmu`, docs/fmu.md).

The controller FMU wraps the generated C of :mod:`fxtgen.codegen.build` unchanged: at the FMU's time
t_k = t0 + k h its outputs are those of one controller sample (docs/control-law.md section 4)
at the current inputs (direct feedthrough), and ``fmi2DoStep`` over exactly h commits it. The
plant FMU integrates the spec's true plant by the RK4 step of
:func:`fxtgen.sim.closed_loop.plant_rk4`
printed by :mod:`fxtgen.codegen.printer`. Each ``.fmu`` holds the model description, the binary for
this host and the sources; zip entries and texts are byte-for-byte deterministic.
"""

from __future__ import annotations

import hashlib
import io
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path

from fxtgen.codegen.build import CASADI_VERSION, STRICT_FLAGS, Codegen, compile_shared
from fxtgen.codegen.printer import print_kernel
from fxtgen.derive.law import Law
from fxtgen.errors import FxtError
from fxtgen.output import MANIFEST_BYTES, FileKind, check_file, write_file
from fxtgen.sim.closed_loop import plant_rk4
from fxtgen.version import __version__

#: Fixed zip entry time (the earliest a zip can hold), so that equal contents give equal bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class Variable:
    """One ScalarVariable of a model description."""

    name: str
    vr: int
    causality: str
    variability: str
    description: str
    kind: str = "Real"
    initial: str | None = None
    start: str | None = None


@dataclass(frozen=True)
class Unit:
    """An FMU before compilation: model description, sources, and which sources to compile."""

    ident: str
    model_description: str
    sources: dict[str, str]
    compiled: tuple[str, ...]  # the first one names the library and sets the compile plan


def _real(value: float) -> str:
    return repr(float(value))


def _guid(ident: str, gen: Codegen) -> str:
    key = f"{ident}\0{gen.chain.spec_hash}\0fxtgen {__version__}\0casadi {CASADI_VERSION}"
    return "{" + str(uuid.UUID(bytes=hashlib.sha256(key.encode()).digest()[:16])) + "}"


def _check_names(ident: str, variables: list[Variable]) -> None:
    seen: set[str] = set()
    for v in variables:
        if v.name in seen:
            raise FxtError(
                f"FMU {ident}: two variables named {v.name!r} (a state or the input "
                "is named like an FMU output: rename it in the spec)"
            )
        seen.add(v.name)


def _model_description(
    gen: Codegen,
    ident: str,
    description: str,
    variables: list[Variable],
    outputs: list[tuple[int, list[int]]],
    sources: tuple[str, ...],
    variable_step: bool,
) -> str:
    _check_names(ident, variables)
    ch = gen.chain
    return gen.env.get_template("fmu/modelDescription.xml.j2").render(
        banner=gen.banner("xml"),
        model_name=ident,
        guid=_guid(ident, gen),
        description=description,
        version=__version__,
        ident=ident,
        variable_step="true" if variable_step else "false",
        source_files=sources,
        stop_time=_real(ch.t_final),
        step_size=_real(ch.sample_time),
        variables=variables,
        outputs=outputs,
    )


def reference_inputs(N: int) -> list[str]:
    """Names of the y_d inputs under `reference: input`: y_d, y_d_der1, .., y_d_derN."""
    return ["y_d"] + [f"y_d_der{k}" for k in range(1, N + 1)]


def controller_unit(gen: Codegen) -> Unit:
    """The controller FMU ``<name>``: inputs x (and y_d, ..), outputs u, status, z, zeta, theta.
    Long by design: the declarative list of the FMU's variables (valueReference order) and the
    one template render that uses them."""
    if gen.precision != "double":
        raise FxtError("an FMU exchanges fmi2Real (double): build it with precision double")
    ch, name = gen.chain, gen.name
    N = ch.N
    inputs = [
        Variable(x, k, "input", "continuous", f"plant state {x}, sampled at t_k", start=_real(x0))
        for k, (x, x0) in enumerate(zip(ch.plant_states, ch.initial_state, strict=True))
    ]
    if ch.reference is None:
        inputs += [
            Variable(
                y,
                ch.n + k,
                "input",
                "continuous",
                f"reference y_d and its derivatives up to order {N} (index {k})",
                start=_real(0.0),
            )
            for k, y in enumerate(reference_inputs(N))
        ]
    n_in = len(inputs)
    outs = [
        Variable(
            ch.input,
            n_in,
            "output",
            "continuous",
            "control input for [t_k, t_k + h) (on a fault: as the status says)",
        )
    ]
    outs += [
        Variable(f"z_{i}", n_in + i, "output", "continuous", f"z_{i} of the sample at t_k (eq. 4)")
        for i in range(1, N + 1)
    ]
    outs += [
        Variable(
            f"zeta_{i}",
            n_in + N + i,
            "output",
            "continuous",
            f"zeta_{i} of the sample at t_k (eq. 5)",
        )
        for i in range(1, N + 1)
    ]
    outs += [
        Variable(
            f"theta_{i}",
            n_in + 2 * N + i,
            "output",
            "discrete",
            f"adaptive parameter theta_{i} at t_k (eq. 19, 39, 58)",
        )
        for i in range(1, N + 1)
    ]
    outs.append(
        Variable(
            "status",
            0,
            "output",
            "discrete",
            "controller status of the sample at t_k: 0 OK, 1 NONFINITE, 2 CONSTRAINT, 3 NEWTON",
            kind="Integer",
        )
    )
    variables = inputs + outs
    feed = list(range(1, n_in + 1))
    outputs = [
        (n_in + 1 + j, [] if v.name.startswith("theta_") else feed) for j, v in enumerate(outs)
    ]
    sources = gen.render()
    wrapper = f"{name}_fmu.c"
    lit = gen.env.filters["lit"]
    text = gen.env.get_template("fmu/controller.c.j2").render(
        banner=gen.banner("c"),
        name=name,
        NAME=name.upper(),
        N=N,
        h=lit(ch.sample_time),
        reference_input=ch.reference is None,
        fallback=ch.fallback is not None,
        n_in=n_in,
        vr_u=n_in,
        input_start=[lit(float(str(v.start))) for v in inputs],  # every input has a start
        guid=_guid(name, gen),
        ident=name,
    )
    files = {f"{name}.h": sources[f"{name}.h"], f"{name}.c": sources[f"{name}.c"], wrapper: text}
    description = (
        f"fxtgen controller {name}: adaptive fixed-time NN backstepping (Entropy "
        f"2022, 24(5), 737), N = {N}, fixed communication step {ch.sample_time} s"
    )
    md = _model_description(
        gen, name, description, variables, outputs, (f"{name}.c", wrapper), variable_step=False
    )
    return Unit(name, md, files, (f"{name}.c", wrapper))  # the compile plan follows <name>.c


def plant_unit(gen: Codegen) -> Unit:
    """The plant FMU ``<name>_plant``: input u, outputs x, parameters x(0)."""
    ch = gen.chain
    ident = f"{ch.name}_plant"
    n = ch.n
    u0 = ch.u0 if ch.extended else 0.0
    variables = [
        Variable(
            ch.input,
            0,
            "input",
            "continuous",
            "plant input, held over each communication step",
            start=_real(u0),
        )
    ]
    variables += [
        Variable(x, 1 + k, "output", "continuous", f"plant state {x}")
        for k, x in enumerate(ch.plant_states)
    ]
    variables += [
        Variable(
            f"{x}_0",
            1 + n + k,
            "parameter",
            "fixed",
            f"initial value of {x}",
            initial="exact",
            start=_real(x0),
        )
        for k, (x, x0) in enumerate(zip(ch.plant_states, ch.initial_state, strict=True))
    ]
    lit = gen.env.filters["lit"]
    # the step of exactly h is printed from plant_rk4(ch, h) itself: CasADi folds the constant
    # h into the plant's constants, so that only it gives `fxtgen simulate`'s plant bit for bit
    kernels = [
        print_kernel(
            plant_rk4(ch, ch.sample_time),
            "plant_rk4_fixed",
            "fmi2Real",
            "double",
            args=("t", "x", "u"),
        ),
        print_kernel(plant_rk4(ch), "plant_rk4", "fmi2Real", "double", args=("t", "x", "u", "h")),
    ]
    wrapper = f"{ident}.c"
    text = gen.env.get_template("fmu/plant.c.j2").render(
        banner=gen.banner("c"),
        name=ch.name,
        input=ch.input,
        n=n,
        h=lit(ch.sample_time),
        kernels=kernels,
        x_start=[lit(v) for v in ch.initial_state],
        guid=_guid(ident, gen),
        ident=ident,
    )
    description = (
        f"fxtgen true plant of {ch.name}: RK4 with the input held, sub-steps of at "
        f"most {ch.sample_time} s"
    )
    md = _model_description(
        gen,
        ident,
        description,
        variables,
        [(2 + k, []) for k in range(n)],
        (wrapper,),
        variable_step=True,
    )
    return Unit(ident, md, {wrapper: text}, (wrapper,))


def fmi_platform() -> tuple[str, str, Path]:
    """(FMI 2.0 platform folder, shared library suffix, FMI 2.0 header folder) of this host."""
    try:
        import fmpy
    except ImportError as err:
        raise FxtError(
            "FMU export compiles against the FMI 2.0 headers that FMPy ships: "
            "pip install fmpy (or fxtgen[fmu])"
        ) from err
    return fmpy.platform, fmpy.sharedLibraryExtension, Path(fmpy.__file__).parent / "c-code"


def _ours(path: Path) -> bool:
    """True when ``path`` is an FMU that fxtgen wrote (so it may be replaced)."""
    try:
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("modelDescription.xml")
            return info.file_size <= MANIFEST_BYTES and b'generationTool="fxtgen ' in z.read(info)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, NotImplementedError):
        return False


FMU = FileKind("an FMU", _ours)


def _target(directory: Path, ident: str) -> Path:
    target = Path(directory) / f"{ident}.fmu"
    check_file(target, FMU)
    return target


def zip_entries(unit: Unit, binary: bytes, platform: str, suffix: str) -> list[tuple[str, bytes]]:
    """The files of the .fmu in archive order (model description first)."""
    entries = [("modelDescription.xml", unit.model_description.encode())]
    entries.append((f"binaries/{platform}/{unit.ident}{suffix}", binary))
    entries += [(f"sources/{k}", v.encode()) for k, v in sorted(unit.sources.items())]
    return entries


def write_fmu(unit: Unit, directory: Path, cc: str | None = None) -> Path:
    """Compile ``unit`` (in a temporary folder) and write ``directory/<ident>.fmu`` atomically
    (a temporary file beside it, then a rename)."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise FxtError(f"cannot write the FMU into {directory}: {err.strerror}") from err
    target = _target(directory, unit.ident)
    platform, suffix, include = fmi_platform()
    with tempfile.TemporaryDirectory(prefix=f"fxtgen-{unit.ident}-") as tmp_name:
        tmp = Path(tmp_name)
        for fname, text in unit.sources.items():
            (tmp / fname).write_text(text)
        main, *rest = unit.compiled
        lib = compile_shared(
            tmp,
            Path(main).stem,
            cc=cc,
            flags=[*STRICT_FLAGS, "-fvisibility=hidden", f"-I{include}"],
            extra=tuple(str(tmp / f) for f in rest),
        )
        entries = zip_entries(unit, lib.read_bytes(), platform, suffix)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for arcname, data in entries:
            info = zipfile.ZipInfo(arcname, ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, data)
    return write_file(target, buf.getvalue(), FMU)


def export(
    law: Law,
    directory: Path,
    spec_file: str = "<python>",
    plant: bool = True,
    cc: str | None = None,
) -> list[Path]:
    """Write ``<name>.fmu`` (and ``<name>_plant.fmu``) into ``directory``."""
    gen = Codegen(law, "double", spec_file)
    units = [controller_unit(gen)] + ([plant_unit(gen)] if plant else [])
    for u in units:  # refuse before writing anything
        _target(directory, u.ident)
    return [write_fmu(u, directory, cc) for u in units]
