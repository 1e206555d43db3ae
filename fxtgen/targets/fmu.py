"""FMI 2.0 and FMI 3.0 co-simulation FMUs of a controller and of its true plant (`fxtgen fmu`,
docs/fmu.md).

What the two standards share (the model part of each FMU, its variables, the FMU state
machine and serialization, the zip) is written once; a :class:`Standard` in :data:`STANDARDS`
holds what differs (the C templates ``fmu/<fmi>_*.c.j2``, the model description, the platform
folder, the file names). The controller FMU wraps the generated C of
:mod:`fxtgen.codegen.build` unchanged: at the FMU's time t_k = t0 + k h its outputs are those
of one controller sample (docs/control-law.md section 4) at the current inputs (direct
feedthrough), and a DoStep over exactly h commits it. The plant FMU integrates the spec's
true plant by the RK4 step of :func:`fxtgen.sim.closed_loop.plant_rk4` printed by
:mod:`fxtgen.codegen.printer`. Each ``.fmu`` holds the model description, the binary for this
host and the sources; zip entries and texts are byte-for-byte deterministic.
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
from fxtgen.model.status import CODES
from fxtgen.output import MANIFEST_BYTES, FileKind, check_file, write_file
from fxtgen.sim.closed_loop import plant_rk4
from fxtgen.version import __version__

#: Fixed zip entry time (the earliest a zip can hold), so that equal contents give equal bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class Standard:
    """One FMI version: its C templates (``fmu/<fmi>_types|head|api.c.j2``), model description
    template, type names, how value references and dependencies are numbered, file names."""

    fmi: str  # "fmi2": prefix of the C templates and of the FMI functions
    version: str  # fmiVersion
    model_description: str  # template of modelDescription.xml
    types: dict[str, str]  # the model's kinds (Real, Integer) as this standard's XML elements
    platform_attr: str  # the attribute of fmpy naming this host's binaries folder
    suffix: str  # appended to the model identifiers (and the .fmu names)
    wrapper: str  # the controller's wrapper source is <name><wrapper>.c
    shared_vrs: bool  # FMI 2: value references per type (status is Integer 0); FMI 3: one space
    time_variable: bool  # FMI 3: the independent variable `time` is declared
    by_vr: bool  # dependencies by value reference (FMI 3), else by variable index (FMI 2)
    build_description: bool  # sources/buildDescription.xml (FMI 3) instead of <SourceFiles>


FMI2 = Standard(
    "fmi2",
    "2.0",
    "fmu/modelDescription.xml.j2",
    {"Real": "Real", "Integer": "Integer"},
    "platform",
    "",
    "_fmu",
    shared_vrs=False,
    time_variable=False,
    by_vr=False,
    build_description=False,
)
FMI3 = Standard(
    "fmi3",
    "3.0",
    "fmu/modelDescription3.xml.j2",
    {"Real": "Float64", "Integer": "Int32"},
    "platform_tuple",
    "_fmi3",
    "_fmi3",
    shared_vrs=True,
    time_variable=True,
    by_vr=True,
    build_description=True,
)
#: The FMI versions `fxtgen fmu --fmi` writes, by their number.
STANDARDS = {"2": FMI2, "3": FMI3}


def standards_of(fmi: str) -> tuple[Standard, ...]:
    """The standards of `--fmi`: "2", "3" or "both"."""
    if fmi == "both":
        return tuple(STANDARDS.values())
    if fmi not in STANDARDS:
        raise FxtError(f"fmi: {fmi!r} is not an FMI version fxtgen writes (2, 3 or both)")
    return (STANDARDS[fmi],)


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

    standard: Standard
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


def _with_time(std: Standard, variables: list[Variable]) -> tuple[list[Variable], int]:
    """The variables with FMI 3's independent variable `time` first (its value reference
    after all others), and that value reference (unused under FMI 2)."""
    vr_time = max(v.vr for v in variables) + 1
    if not std.time_variable:
        return variables, vr_time
    time = Variable("time", vr_time, "independent", "continuous", "the FMU's time")
    return [time, *variables], vr_time


def _model_description(
    gen: Codegen,
    unit: tuple[Standard, str],
    description: str,
    variables: list[Variable],
    outputs: list[tuple[Variable, list[Variable]]],
    sources: tuple[str, ...],
    variable_step: bool,
) -> dict[str, str]:
    """modelDescription.xml (and FMI 3's sources/buildDescription.xml) of the FMU ``unit``
    (standard, identifier); ``outputs``: each output with the inputs it depends on."""
    std, ident = unit
    _check_names(ident, variables)
    ch = gen.chain
    position = {v.name: k + 1 for k, v in enumerate(variables)}  # FMI 2 indices

    def ref(v: Variable) -> int:
        return v.vr if std.by_vr else position[v.name]

    context = {
        "banner": gen.banner("xml"),
        "model_name": ident,
        "guid": _guid(ident, gen),
        "description": description,
        "version": __version__,
        "ident": ident,
        "variable_step": "true" if variable_step else "false",
        "source_files": sources,
        "stop_time": _real(ch.t_final),
        "step_size": _real(ch.sample_time),
        "variables": variables,
        "types": std.types,
        "outputs": [(ref(o), [ref(d) for d in deps]) for o, deps in outputs],
    }
    texts = {"modelDescription.xml": gen.env.get_template(std.model_description).render(context)}
    if std.build_description:
        template = gen.env.get_template("fmu/buildDescription.xml.j2")
        texts["buildDescription.xml"] = template.render(context)
    return texts


def _c_context(gen: Codegen, std: Standard, ident: str, vr_time: int) -> dict[str, object]:
    """What every FMU wrapper template needs besides the model's own values."""
    return {
        "banner": gen.banner("c"),
        "fmi": std.fmi,
        "fmi_version": std.version,
        "guid": _guid(ident, gen),
        "ident": ident,
        "vr_time": vr_time,
    }


def reference_inputs(N: int) -> list[str]:
    """Names of the y_d inputs under `reference: input`: y_d, y_d_der1, .., y_d_derN."""
    return ["y_d"] + [f"y_d_der{k}" for k in range(1, N + 1)]


#: the controller FMU's outputs per step i after u, in valueReference order: name, variability,
#: description
STEP_OUTPUTS = (
    ("z", "continuous", "z_{i} of the sample at t_k (eq. 4)"),
    ("zeta", "continuous", "zeta_{i} of the sample at t_k (eq. 5)"),
    ("theta", "discrete", "adaptive parameter theta_{i} at t_k (eq. 19, 39, 58)"),
)


def controller_unit(gen: Codegen, std: Standard = FMI2) -> Unit:
    """The controller FMU ``<name>``: inputs x (and y_d, ..), outputs u, status, z, zeta, theta.
    Long by design: the declarative list of the FMU's variables (valueReference order) and the
    one template render that uses them."""
    if gen.precision != "double":
        raise FxtError("an FMU exchanges 64-bit floats (double): build it with precision double")
    ch, name = gen.chain, gen.name
    ident = name + std.suffix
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
    for first, (q, variability, what) in enumerate(STEP_OUTPUTS):
        outs += [
            Variable(f"{q}_{i}", n_in + first * N + i, "output", variability, what.format(i=i))
            for i in range(1, N + 1)
        ]
    vr_status = n_in + 1 + 3 * N if std.shared_vrs else 0
    outs.append(
        Variable(
            "status",
            vr_status,
            "output",
            "discrete",
            "controller status of the sample at t_k: "
            + ", ".join(f"{c.value} {c.name}" for c in CODES.step),
            kind="Integer",
        )
    )
    params = gen.parameter_context()["params"]
    vr_param = n_in + 1 + 3 * N + (1 if std.shared_vrs else 0)  # after status in one space
    tunables = [
        Variable(
            p["name"],
            vr_param + p["index"],
            "parameter",
            "tunable",
            f"run-time parameter {p['name']} (`tunable:`), in {p['range']}"
            + (f" and above |z_{p['step']}|" if p["bound"] else "")
            + "; settable between steps",
            initial="exact",
            start=_real(float(p["default_text"])),
        )
        for p in params
    ]
    variables, vr_time = _with_time(std, inputs + outs + tunables)
    outputs = [(v, [] if v.name.startswith("theta_") else inputs) for v in outs]
    sources = gen.render()
    wrapper = f"{name}{std.wrapper}.c"
    lit = gen.env.filters["lit"]
    text = gen.env.get_template("fmu/controller.c.j2").render(
        _c_context(gen, std, ident, vr_time),
        name=name,
        NAME=name.upper(),
        N=N,
        h=lit(ch.sample_time),
        reference_input=ch.reference is None,
        fallback=ch.fallback is not None,
        n_in=n_in,
        vr_u=n_in,
        vr_status=vr_status,
        input_start=[lit(float(str(v.start))) for v in inputs],  # every input has a start
        params=params,
        NP=len(params),
        vr_param=vr_param,
    )
    files = {f"{name}.h": sources[f"{name}.h"], f"{name}.c": sources[f"{name}.c"], wrapper: text}
    description = (
        f"fxtgen controller {name}: adaptive fixed-time NN backstepping (Entropy "
        f"2022, 24(5), 737), N = {N}, fixed communication step {ch.sample_time} s"
    )
    compiled = (f"{name}.c", wrapper)  # the compile plan follows <name>.c
    md = _model_description(
        gen, (std, ident), description, variables, outputs, compiled, variable_step=False
    )
    return Unit(std, ident, md.pop("modelDescription.xml"), {**files, **md}, compiled)


def plant_unit(gen: Codegen, std: Standard = FMI2) -> Unit:
    """The plant FMU ``<name>_plant``: input u, outputs x, parameters x(0)."""
    ch = gen.chain
    ident = f"{ch.name}_plant{std.suffix}"
    n = ch.n
    u0 = ch.u0 if ch.extended else 0.0
    u = Variable(
        ch.input,
        0,
        "input",
        "continuous",
        "plant input, held over each communication step",
        start=_real(u0),
    )
    xs = [
        Variable(x, 1 + k, "output", "continuous", f"plant state {x}")
        for k, x in enumerate(ch.plant_states)
    ]
    x0s = [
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
    variables, vr_time = _with_time(std, [u, *xs, *x0s])
    lit = gen.env.filters["lit"]
    # the step of exactly h is printed from plant_rk4(ch, h) itself: CasADi folds the constant
    # h into the plant's constants, so that only it gives `fxtgen simulate`'s plant bit for bit
    kernels = [
        print_kernel(
            plant_rk4(ch, ch.sample_time),
            "plant_rk4_fixed",
            "fmu_real",
            "double",
            args=("t", "x", "u"),
        ),
        print_kernel(plant_rk4(ch), "plant_rk4", "fmu_real", "double", args=("t", "x", "u", "h")),
    ]
    wrapper = f"{ident}.c"
    text = gen.env.get_template("fmu/plant.c.j2").render(
        _c_context(gen, std, ident, vr_time),
        name=ch.name,
        input=ch.input,
        n=n,
        h=lit(ch.sample_time),
        kernels=kernels,
        x_start=[lit(v) for v in ch.initial_state],
    )
    description = (
        f"fxtgen true plant of {ch.name}: RK4 with the input held, sub-steps of at "
        f"most {ch.sample_time} s"
    )
    md = _model_description(
        gen,
        (std, ident),
        description,
        variables,
        [(x, []) for x in xs],
        (wrapper,),
        variable_step=True,
    )
    return Unit(std, ident, md.pop("modelDescription.xml"), {wrapper: text, **md}, (wrapper,))


def fmi_platform(std: Standard = FMI2) -> tuple[str, str, Path]:
    """(platform folder of ``std``, shared library suffix, FMI header folder) of this host."""
    try:
        import fmpy
    except ImportError as err:
        raise FxtError(
            "FMU export compiles against the FMI 2.0 and 3.0 headers that FMPy ships: "
            "pip install fmpy (or fxtgen[fmu])"
        ) from err
    folder = getattr(fmpy, std.platform_attr)
    return folder, fmpy.sharedLibraryExtension, Path(fmpy.__file__).parent / "c-code"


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
    platform, suffix, include = fmi_platform(unit.standard)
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
    standards: tuple[Standard, ...] = (FMI2,),
) -> list[Path]:
    """Write ``<name>.fmu`` (and ``<name>_plant.fmu``) into ``directory`` for each of
    ``standards`` (FMI 3: ``<name>_fmi3.fmu``, ``<name>_plant_fmi3.fmu``)."""
    gen = Codegen(law, "double", spec_file)
    units = [
        unit(gen, std)
        for std in standards
        for unit in ((controller_unit, plant_unit) if plant else (controller_unit,))
    ]
    for u in units:  # refuse before writing anything
        _target(directory, u.ident)
    return [write_fmu(u, directory, cc) for u in units]
