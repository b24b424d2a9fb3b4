"""Adapted IPC baseline parameters (docs/methods.md): which come from IPC (Liu et al. 2024), which the project fixes for
every method, and which are ours (IPC's LiDAR-map pipeline does not carry over to a known box map as is)."""
from __future__ import annotations

from dataclasses import dataclass

from hfmpc.common.errors import InputError
from hfmpc.services.planner.numeric_fields import normalise_numeric_fields

_INTEGER_FIELDS = ("horizon_stages", "osqp_max_iter")
DESIGNS = ("adapted", "ipc")
# IPC's own MPC (hku-mars/IPC, IPC/config/param.yaml and IPC/include/mpc.cpp): position error weight R_p on every
# stage, terminal R_pN, R_vN, R_aN on the last (the terminal block replaces the stage block there), no velocity,
# acceleration or jerk weight on the stages (R_v = R_a = R_u = 0), and R_u_con = 0.2 on the jerks. mpc.cpp builds
# R_u_con as a jerk-difference band (2R on the diagonal, −2R below it; R at both ends) and hands the Hessian to
# OSQP, which reads only its upper triangle: what IPC solves is the diagonal alone, 0.2·(1, 2, ..., 2, 1) per
# axis, with no difference coupling. That is what `design = "ipc"` solves too.
IPC_WEIGHTS = {"R_p": 1000.0, "R_pN": 2000.0, "R_vN": 1000.0, "R_aN": 1000.0, "R_u_con": 0.2}
# IPC's reference (IPC/src/planner.cpp): the A* path resampled every path_dis = 0.05 m, the stage-k reference
# ref_dis = 6 samples beyond stage k − 1's (the first at the path point nearest the vehicle), its velocity the
# difference of consecutive references over the 0.1 s step: 0.3 m a stage, 3 m/s, whatever the vehicle's limits.
IPC_REFERENCE_SPACING_M = 6 * 0.05
IPC_OSQP_MAX_ITER = 4000        # IPC runs OSQP (through osqp-eigen) at its default iteration cap
_NONNEGATIVE_FIELDS = ("q_a", "q_j", "q_dj", "astar_margin_m", "los_margin_m", "corridor_shrink_m")


@dataclass(frozen=True)
class IpcConfig:
    # "adapted": the weights, reference and numerics below (ours). "ipc": IPC's own cost (IPC_WEIGHTS) and
    # reference (IPC_REFERENCE_SPACING_M), OSQP at HF-MPC's tolerance (the cost scaled to HF-MPC's magnitude,
    # the same eps_abs), the same corridors, limits and front end.
    design: str = "adapted"
    # IPC's backend: linear jerk MPC with a 0.10 s prediction step, N = 15, re-solved at 100 Hz.
    dt_s: float = 0.1
    horizon_stages: int = 15
    rate_hz: float = 100.0
    # docs/methods.md / shared with HF-MPC: cruise speed; the reference slows into the goal as min(v, sqrt(2 a_max d)).
    cruise_speed_mps: float = 0.95
    # Ours: the reference speed ramps up from the vehicle's speed along the path at most this fast (half of
    # a_max: the jerk limit makes the full a_max unreachable at first), so the corridors a stage is assigned to
    # stay reachable.
    reference_ramp_mps2: float = 1.25
    # Ours: tracking weights of the MPC (position and velocity to the path reference, acceleration, jerk and jerk
    # change), terminal multiplier on the last stage's position and velocity terms.
    q_p: float = 4.0
    q_v: float = 1.0
    q_a: float = 0.1
    q_j: float = 0.02
    q_dj: float = 0.2
    terminal_factor: float = 4.0
    # Ours: A* searches the voxels whose centres keep this much beyond the inflation from obstacles and faces
    # (IPC plans on an inflated map too), falling back to the plain free set Ω when start or goal is not
    # connected there; a route hugging the inflated obstacles would leave corridors a few cm wide.
    astar_margin_m: float = 0.1
    # Ours: a shortcut must keep this much beyond the inflation from every obstacle and workspace face (when no
    # shortcut does, the raw A* edge is kept with the bare inflation), so paths do not graze inflated obstacles.
    los_margin_m: float = 0.05
    # Ours (the "shrunk for the vehicle" of docs/methods.md): corridor bounding box = the segment's bounding box grown
    # by this, cut to the inflated workspace; obstacle planes are pushed toward the segment by up to
    # corridor_shrink_m, never past it.
    corridor_box_margin_m: float = 0.6
    # Ours: path segments longer than this are cut into equal pieces before the corridors are built, so that
    # each corridor stays local (as IPC's, built around short pieces of its path) and has few planes.
    max_segment_m: float = 1.5
    corridor_shrink_m: float = 0.05
    # Ours: QP numerics. Rows are tightened by these margins plus 2·eps_abs times their sensitivity; an OSQP
    # answer is used only if its exact rollout satisfies the untightened constraints. The iteration cap bounds
    # every solve the same way (deterministic offline episodes: no wall-clock limit).
    position_margin_m: float = 2e-3
    limit_margin_fraction: float = 1e-2
    osqp_eps_abs: float = 1e-2
    osqp_rho: float = 0.1
    osqp_max_iter: int = 400

    def __post_init__(self) -> None:
        if self.design not in DESIGNS:
            raise InputError("design", self.design, f"must be one of {', '.join(DESIGNS)}")
        normalise_numeric_fields(self, integers=_INTEGER_FIELDS, nonnegative=_NONNEGATIVE_FIELDS, others=("design",))
        ticks = self.dt_s * self.rate_hz
        if abs(ticks - round(ticks)) > 1e-9 or round(ticks) < 1:
            raise InputError("rate_hz", self.rate_hz, f"one stage (dt_s = {self.dt_s} s) must be a whole number "
                                                       "of solve periods")
        if self.limit_margin_fraction >= 0.5:
            raise InputError("limit_margin_fraction", self.limit_margin_fraction, "must be < 0.5")

    @classmethod
    def ipc_own(cls, **changes) -> IpcConfig:
        """IPC's own MPC design (`design = "ipc"`) with its solver's iteration cap (OSQP's default, 4000)."""
        return cls(**{"design": "ipc", "osqp_max_iter": IPC_OSQP_MAX_ITER, **changes})

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def ticks_per_stage(self) -> int:
        return int(round(self.dt_s * self.rate_hz))
