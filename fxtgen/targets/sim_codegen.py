"""The closed-loop simulator's C (:mod:`fxtgen.targets.sim`): the true plant and the nominal
model (their parameters left as inputs, so that a scenario can override them) and y_d(t) printed
by :func:`fxtgen.codegen.printer.print_kernel` beside the controller's own files, and the
templates that close the loop (``templates/sim.c.j2``). Apart from :mod:`fxtgen.targets.sim`,
so that loading a compiled simulator (a campaign's Dask workers) imports neither CasADi nor the
code generator.
"""

from __future__ import annotations

import json

import casadi as ca

from fxtgen.codegen.build import Codegen
from fxtgen.codegen.printer import print_kernel
from fxtgen.derive.law import Law
from fxtgen.derive.symbolic import to_sx
from fxtgen.errors import FxtError
from fxtgen.model import scale
from fxtgen.model.expr import Expr
from fxtgen.model.problem import Spec
from fxtgen.report.metrics import ERROR_AFTER_TIMES
from fxtgen.spec import limits

#: the longest compute delay of a scenario (samples; the ring buffer on the C's stack)
DELAY_MAX = 64


def _plant_function(spec: Spec, exprs, name: str) -> ca.Function:
    """(t, x, u, p) -> x' of ``exprs`` with the spec's parameters as the inputs p."""
    t, u = ca.SX.sym("t"), ca.SX.sym("u")
    x = ca.SX.sym("x", len(spec.states))
    p = ca.SX.sym("p", max(len(spec.parameters), 1))
    env: dict[str, ca.SX] = {s: x[j] for j, s in enumerate(spec.states)}
    env.update({k: p[j] for j, k in enumerate(spec.parameters)})
    env.update({spec.input: u, "t": t})
    return ca.Function(name, [t, x, u, p], [ca.vertcat(*[to_sx(f, env) for f in exprs])])


class SimCodegen(Codegen):
    """The controller's files plus ``<name>_sim.c``, ``<name>_sim.h`` and ``<name>_sim.py``."""

    def __init__(
        self, law: Law, spec: Spec, spec_file: str = "<python>", disturbance: Expr | None = None
    ):
        super().__init__(law, "double", spec_file)
        if law.chain.reference is None:
            raise FxtError(
                "the simulator needs a reference expression (`reference: input` "
                "supplies y_d only at run time)"
            )
        self.spec = spec
        self.disturbance = disturbance  # an expression in t added to the last state equation

    def sim_context(self) -> dict:
        ch, spec = self.chain, self.spec
        real = "double"
        t = ca.SX.sym("t")
        assert ch.reference is not None  # refused in __init__
        # y_d of the scenario: its tunable parameters (`tunable:`) from the scenario's params
        cp = ca.SX.sym("cp", max(len(ch.tunables), 1))
        tuned = {tn.key: cp[j] for j, tn in enumerate(ch.tunables) if tn.key in ch.model_parameters}
        yd_expr = to_sx(ch.reference, {"t": t, **tuned})
        reads = bool(tuned) and ca.depends_on(yd_expr, cp)
        yd = ca.Function("reference", [t, cp] if reads else [t], [yd_expr])
        plants = {"plant_true": spec.plant or spec.dynamics, "plant_nominal": spec.dynamics}
        kernels = [
            print_kernel(
                _plant_function(spec, exprs, name),
                name,
                real,
                "double",
                ("t", "x", "u", "p"),
                ("dx",),
            )
            for name, exprs in plants.items()
        ]
        args = ("t", "cp") if reads else ("t",)
        kernels.append(print_kernel(yd, "reference", real, "double", args, ("yd",)))
        if self.disturbance is not None:
            d = ca.Function("state_disturbance", [t], [to_sx(self.disturbance, {"t": t})])
            kernels.append(print_kernel(d, "state_disturbance", real, "double", ("t",), ("d",)))
        lit = self.env.filters["lit"]
        return {
            **self.context(),
            "kernels": kernels,
            "reference_params": reads,
            "disturbance": self.disturbance is not None,
            "delay_max": DELAY_MAX,
            "NP": len(spec.parameters),
            "parameter_names": list(spec.parameters),
            "true_parameters": {**spec.parameters, **spec.plant_parameters},
            "nominal_parameters": dict(spec.parameters),
            "error_after": list(ERROR_AFTER_TIMES),
            "settle_eps": lit(ch.nonsingular_eps or 0.05),
            "settle_eps_value": ch.nonsingular_eps or 0.05,
            "output_tol": lit(scale.output_tolerance(ch.box, ch.plant_states[0])),
            "output_tol_value": scale.output_tolerance(ch.box, ch.plant_states[0]),
            "box": {k: list(v) for k, v in ch.box.items() if k in ch.plant_states},
            "kb_values": [s.kb for s in ch.steps],
            "states": list(ch.plant_states),
            "x0": list(ch.initial_state),
            "h_value": ch.sample_time,
            "t_final": ch.t_final,
            "max_samples": repr(float(limits.SAMPLES)),
            "max_substeps": limits.SUBSTEPS,
            **self.scenario_parameters(),
        }

    def scenario_parameters(self) -> dict:
        """The controller's run-time parameters as scenario fields (`tunable:`): their names
        and defaults, and the kb_i the metrics divide |z_i| by (the scenario's own where kb
        is a parameter)."""
        params = self.parameter_context()["params"]
        macro = {p["name"]: p["macro"] for p in params}
        kb = [
            f"st->params.value[{macro[f'kb_{s.index}']}]"
            if f"kb_{s.index}" in macro
            else self.env.filters["lit"](s.kb)
            for s in self.chain.steps
        ]
        return {
            "NCP": len(params),
            "controller_parameters": {p["name"]: float(p["default_text"]) for p in params},
            "sim_kb": kb,
            "sim_kb_tunable": any(f"kb_{s.index}" in macro for s in self.chain.steps),
        }

    def render(self) -> dict[str, str]:
        out = super().render()
        ctx = self.sim_context()
        for suffix, template in (
            ("_sim.h", "sim.h.j2"),
            ("_sim.c", "sim.c.j2"),
            ("_sim.py", "sim_binding.py.j2"),
        ):
            c = ctx if suffix != "_sim.py" else {**ctx, "banner": self.banner("#")}
            out[self.name + suffix] = self.env.get_template(template).render(**c)
        out.pop("manifest.json")
        out["manifest.json"] = json.dumps(self.manifest(out), indent=2, sort_keys=True) + "\n"
        return out
