"""Online adaptation of the leader model to the actual lead driver (issue 16; docs/adaptation.md).

The estimator is compiled into the solver library (``codegen/adapt_template.c``): one C call per control step,
no allocation, on the leader's broadcast state that the step receives anyway. It writes the parameters the next
step uses into the step's input vector, so the tree is grown with them without a rebuild. This module holds its
call interface (the option and state layouts, which ``codegen/abi.py`` emits into the C header), its options,
and the loader object the :class:`~sdhl_runtime.solver.Controller` owns when ``adapt`` is on.
"""

from __future__ import annotations

import ctypes
import dataclasses
from dataclasses import dataclass
from typing import Any

from .config import finite_number, known_fields, non_negative_number, positive_number
from .errors import ConfigError, SolverError

# the options vector of <prefix>_adapt_init (AdaptOptions' fields, bounds as lo/hi pairs)
(ADAPT_OPT_MEMORY_S, ADAPT_OPT_FADE_S, ADAPT_OPT_PRIOR_SAMPLES, ADAPT_OPT_V_MIN, ADAPT_OPT_EXCITATION,
 ADAPT_OPT_Z2_CAP, ADAPT_OPT_ADAPT_MEAN, ADAPT_OPT_V0_LO, ADAPT_OPT_V0_HI, ADAPT_OPT_BETA_LO, ADAPT_OPT_BETA_HI,
 ADAPT_OPT_LAM_LO, ADAPT_OPT_LAM_HI, ADAPT_OPT_TAU_R_LO, ADAPT_OPT_TAU_R_HI, ADAPT_OPT_SIGMA0_LO, ADAPT_OPT_SIGMA0_HI,
 ADAPT_OPT_LEN) = range(18)
# the state vector of <prefix>_adapt_state
ADAPT_STATE_PARAMS, ADAPT_STATE_UPDATES, ADAPT_STATE_FROZEN, ADAPT_STATE_SCORED, ADAPT_STATE_FORECAST = 0, 7, 8, 9, 10
ADAPT_STATE_LEN = ADAPT_STATE_FORECAST + 4
ADAPT_MODES = ("off", "on")


@dataclass(frozen=True)
class AdaptOptions:
    """The estimator's constants (docs/adaptation.md argues each)."""

    memory_s: float = 30.0  # s, forgetting time of the data
    fade_s: float = 300.0  # s, time in which the information fades to the prior when no sample carries any
    prior_samples: float = 30.0  # weight of the prior that forgetting keeps (in samples)
    v_min: float = 1.0  # m/s, below it the leader is at standstill: no information on the dynamics
    excitation: float = 0.05  # m/s^2; a sample with |a| and |a_next| below it and |range rate| below 4x is unused
    z2_cap: float = 25.0  # cap on a squared standardised error (5 sigma): one glitch moves sigma0 by little
    # True: the mean dynamics too (v0, beta, lambda, tau_r). The default is sigma0 alone: on the human grid with
    # the shipped per-depth node weights it lowers the NLL as much and leaves the closed loop as it is, while the
    # mean dynamics make both followers 2 % rougher (docs/adaptation.md has both)
    adapt_mean: bool = False
    v0: tuple[float, float] = (5.0, 50.0)  # m/s
    beta: tuple[float, float] = (1e-3, 3.0)  # 1/s
    lam: tuple[float, float] = (0.0, 2.0)  # 1/s
    tau_r: tuple[float, float] = (0.5, 10.0)  # s
    sigma0: tuple[float, float] = (0.02, 3.0)  # sqrt(m)/s

    def __post_init__(self) -> None:
        for name in ("memory_s", "fade_s", "prior_samples", "v_min", "z2_cap"):
            positive_number(f"adapt.{name}", getattr(self, name))
        non_negative_number("adapt.excitation", self.excitation)
        for name in ("v0", "beta", "lam", "tau_r", "sigma0"):
            lo, hi = (finite_number(f"adapt.{name}", x) for x in getattr(self, name))
            if not 0.0 <= lo <= hi or (lo == 0.0 and name not in ("lam", "sigma0")):
                raise ConfigError(f"adapt.{name}", f"bounds must satisfy 0 < lo <= hi, got {(lo, hi)}")

    @classmethod
    def from_mapping(cls, data: Any, where: str = "adapt") -> "AdaptOptions":
        """The options of a params file's ``adapt`` object (its ``mode`` key aside); unknown keys are an error."""
        names = [f.name for f in dataclasses.fields(cls)]
        known_fields(where, data, ["mode", *names])
        kwargs: dict[str, Any] = {}
        for name in names:
            if name not in data:
                continue
            value = data[name]
            if name == "adapt_mean":
                if not isinstance(value, bool):
                    raise ConfigError(f"{where}.{name}", f"must be true or false, got {value!r}")
            elif name in ("v0", "beta", "lam", "tau_r", "sigma0"):
                if not (isinstance(value, (list, tuple)) and len(value) == 2):
                    raise ConfigError(f"{where}.{name}", f"must be [lo, hi], got {value!r}")
                value = tuple(value)
            kwargs[name] = value
        return cls(**kwargs)

    def vector(self) -> list[float]:
        head = [self.memory_s, self.fade_s, self.prior_samples, self.v_min, self.excitation, self.z2_cap,
                1.0 if self.adapt_mean else 0.0]
        return [*head, *self.v0, *self.beta, *self.lam, *self.tau_r, *self.sigma0]

    def replace(self, **changes: Any) -> "AdaptOptions":
        return dataclasses.replace(self, **changes)


class OnlineEstimator:
    """The compiled estimator of one Controller: its workspace and the bound C calls (loaded from the solver
    library). ``update`` reads the leader sample from, and writes the parameters into, the step's input buffer."""

    def __init__(self, lib: Any, prefix: str, in_buf: Any, info_buf: Any, options: AdaptOptions | None = None) -> None:
        try:
            fn = {n: getattr(lib, f"{prefix}_adapt_{n}") for n in ("size", "init", "reset", "interrupt", "update",
                                                                      "state")}
        except AttributeError as exc:
            raise SolverError(f"the solver library lacks the estimator ({exc}); rebuild it with `sdhl generate`") \
                from None
        self.options = options or AdaptOptions()
        self._ws = ctypes.create_string_buffer(int(fn["size"]()))
        self._opt = (ctypes.c_double * ADAPT_OPT_LEN)(*self.options.vector())
        self._state = (ctypes.c_double * ADAPT_STATE_LEN)()
        ws, buf = ctypes.addressof(self._ws), ctypes.addressof(in_buf)
        for name in ("init", "update", "reset", "interrupt", "state"):
            fn[name].argtypes = {"init": (ctypes.c_void_p,) * 3, "update": (ctypes.c_void_p,) * 3,
                                 "state": (ctypes.c_void_p,) * 2}.get(name, (ctypes.c_void_p,))
        fn["update"].restype = ctypes.c_int
        fn["init"].restype = ctypes.c_int
        code = fn["init"](ws, buf, ctypes.addressof(self._opt))
        if code == -2:
            raise ConfigError("adapt", "the online estimator has no linear form of this leader model "
                              "(codegen/adapt_template.c knows paper, fvdm and ou_fvdm)")
        if code != 0:
            raise ConfigError("adapt", f"the estimator refused its prior or options {self.options}")
        # with the previous step's info (its tree's 1 s prediction), or without (None: no step ran on the last sample)
        self._update = fn["update"]
        self._with_info, self._without_info = (ws, buf, ctypes.addressof(info_buf)), (ws, buf, None)
        self._reset, self._interrupt, self._state_fn, self._ws_addr = fn["reset"], fn["interrupt"], fn["state"], ws

    def update(self, previous_step: bool = True) -> int:
        """One sample (the leader fields of the input buffer): the flags of the C call. ``previous_step``: the info
        buffer holds the step that ran on the previous sample."""
        return self._update(*(self._with_info if previous_step else self._without_info))

    def interrupt(self) -> None:
        """The next sample does not follow the last one (the step was not run for a period)."""
        self._interrupt(self._ws_addr)

    def reset(self) -> None:
        """Back to the prior (a new leader)."""
        self._reset(self._ws_addr)

    def state(self) -> dict[str, Any]:
        from .solver import DRIVER_PARAMS

        self._state_fn(self._ws_addr, ctypes.addressof(self._state))
        st = self._state
        return {"params": dict(zip(DRIVER_PARAMS, st[ADAPT_STATE_PARAMS:ADAPT_STATE_PARAMS + len(DRIVER_PARAMS)])),
                "updates": int(st[ADAPT_STATE_UPDATES]), "frozen": int(st[ADAPT_STATE_FROZEN]),
                "scored": int(st[ADAPT_STATE_SCORED]),
                "forecast": tuple(st[ADAPT_STATE_FORECAST:ADAPT_STATE_FORECAST + 4])}  # newest in the ring
