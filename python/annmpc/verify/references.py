"""The Python twins the generated C must reproduce, behind the controller protocol
(reset / step, batch for a whole recorded run):

=================  =======================================  ========================  ==============
C controller        reference (must match)                  float counterpart         exact
=================  =======================================  ========================  ==============
``mpc_f32``         ``mpc.FSMPC`` (float64)                  --                        --
``mpc_q32``         :class:`FixedMPCReference` (bit-exact)   ``FSMPC``                 --
``ann_f32``         :class:`FloatANNReference` (float64,     --                        ``ANNController``
                    same table tanh as the C)                                          (true tanh)
``ann_q32/q16``     :class:`FixedANNReference` (bit-exact)   ``FloatANNReference``     ``ANNController``
=================  =======================================  ========================  ==============

Fixed-point references take the integers ``CController.quantise(x)`` gives the C (round(x *
scale), saturated): the comparison covers the decision and the whole integer debug array (logits
or costs) at every step, which must be 100 % identical.
"""
from __future__ import annotations

import numpy as np

from ..control import features as feat
from ..control.ann import ANNController, ANNModel

Q16_ONE = 1 << 16          # a switch state that is on, as a Q16 input


class FloatANNReference(ANNController):
    """Python float64 twin of the generated float ANN (its table tanh included):
    ``ann_gen.float_emulate`` behind the controller protocol."""

    takes_int = False

    def __init__(self, model: ANNModel, tanh: str = "table"):
        self.tanh = tanh
        super().__init__(model)
        self.name = f"float_emulate({tanh})"

    def _logits(self, inp):
        from ..codegen.ann_gen import float_emulate
        return float_emulate(self.model, inp[None, :], self.tanh)[0]

    def batch(self, X, applied=None) -> np.ndarray:
        from ..codegen.ann_gen import float_emulate
        X = np.asarray(X, dtype=float)
        return float_emulate(self.model, feat.build(self.model.features, X, applied), self.tanh)


class FixedANNReference(ANNController):
    """Bit-exact twin of a generated fixed-point ANN (``ann_gen.fixed_emulate``); integer inputs
    (features that are switch states are 0 or 2^16, as the C's table gives them). The controller
    state machinery is ANNController's; the network is the generator's context, not a model."""

    takes_int = True

    def __init__(self, ctx: dict):
        self.ctx, self.name = ctx, "fixed_emulate"
        self.features = tuple(f["name"] for f in ctx["features"])
        self.state = feat.FeatureState(self.features, dtype=np.int64, one=Q16_ONE)
        self.reset()

    def step(self, xi) -> int:
        return super().step(np.asarray(xi, dtype=np.int64)[:8])

    def _logits(self, inp):
        from ..codegen.ann_gen import fixed_emulate
        return fixed_emulate(self.ctx, inp[None, :])[0]

    def batch(self, Xi, applied=None) -> np.ndarray:
        from ..codegen.ann_gen import fixed_emulate
        Xi = np.asarray(Xi, dtype=np.int64)
        return fixed_emulate(self.ctx, feat.build(self.features, Xi, applied, one=Q16_ONE))


class FixedMPCReference:
    """Bit-exact twin of the generated fixed-point FS-MPC (``mpc_gen.FixedMPCEmulator``)."""

    kind = "fsmpc"
    takes_int = True

    def __init__(self, ctx: dict):
        from ..codegen.mpc_gen import FixedMPCEmulator
        self.ctx, self.name = ctx, "FixedMPCEmulator"
        self.em = FixedMPCEmulator(ctx)
        self.last_costs = None

    def reset(self) -> None:
        self.em.reset()
        self.last_costs = None

    def step(self, xi) -> int:
        u = self.em.step(xi)
        self.last_costs = self.em.costs
        return u

    def sync(self, u: int) -> None:
        """The vector actually applied (delay compensation remembers it)."""
        self.em.applied = int(u)


def design_controller(kind: str, model: ANNModel | None, params, mpc_options, model_L=None, model_C=None):
    """The Python float controller a user simulates for a controller kind (FSMPC, ANNController)."""
    if kind == "fsmpc":
        from ..control.mpc import FSMPC
        return FSMPC(params, mpc_options, model_L=model_L, model_C=model_C)
    return ANNController(model)


def references_for(ctx: dict, model: ANNModel | None, params, mpc_options, tanh: str = "table",
                   model_L=None, model_C=None) -> tuple:
    """(reference, float_reference, exact_reference) of the controller whose full context is
    ``ctx`` (the table in the module docstring): what the C must reproduce, its float design
    (fixed point only) and the model's own function (ANN only). No C is needed."""
    kind, fixed = ctx["kind"], ctx["arithmetic"] == "fixed"
    if kind == "fsmpc":
        fsmpc = design_controller(kind, model, params, mpc_options, model_L, model_C)
        return (FixedMPCReference(ctx), fsmpc, None) if fixed else (fsmpc, None, None)
    exact = ANNController(model)
    if fixed:
        return FixedANNReference(ctx), FloatANNReference(model, tanh), exact
    return FloatANNReference(model, tanh), None, exact
