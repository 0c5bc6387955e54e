"""Joint-level controllers of the simulated Panda station (``station.build_station``).

The arm runs under Drake's ``InverseDynamicsController`` (gravity and
inertia compensated joint PD + I) on ``make_controller_plant``; the two fingers
under their own force-limited position (PD) control, like the real Franka hand.
A :class:`PlanCommander` plays a joint trajectory for the arm and a width
trajectory for the hand; new plans are handed to it between simulation
segments (``set_plan``), so one simulator can run several motions in a row.
"""

from __future__ import annotations

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from f3rm_drake.systems.world import ARM_DOFS, FINGER_OPEN, add_panda


class PlanCommander(LeafSystem):
    """Plays the current plan: desired arm state (the arm trajectory's first 7 rows,
    padded to 9 q + 9 v with the finger command for the controller) and the
    desired finger position. Times are absolute sim times."""

    def __init__(self, q_start: np.ndarray, finger_start: float = FINGER_OPEN) -> None:
        super().__init__()
        self._arm: Trajectory = PiecewisePolynomial(np.asarray(q_start, float).reshape(-1, 1))
        self._finger: Trajectory = PiecewisePolynomial(np.array([[finger_start]]))
        self.DeclareVectorOutputPort("desired_state", 2 * (ARM_DOFS + 2), self._calc_state)
        self.DeclareVectorOutputPort("finger_position", 1, self._calc_finger)

    def set_plan(self, arm: Trajectory | None = None, finger: Trajectory | None = None) -> None:
        """Replaces the arm and/or finger trajectory (call between simulation segments)."""
        if arm is not None:
            self._arm = arm
        if finger is not None:
            self._finger = finger

    @property
    def arm(self) -> Trajectory:
        return self._arm

    @property
    def finger(self) -> Trajectory:
        return self._finger

    @staticmethod
    def _clamped(traj: Trajectory, t: float) -> tuple[np.ndarray, np.ndarray]:
        tc = min(max(t, traj.start_time()), traj.end_time())
        q = traj.value(tc).ravel()
        inside = traj.start_time() < t < traj.end_time()
        v = traj.EvalDerivative(tc, 1).ravel() if inside else np.zeros_like(q)
        return q, v

    def _calc_state(self, context, output: BasicVector) -> None:
        q, v = self._clamped(self._arm, context.get_time())
        q, v = q[:ARM_DOFS], v[:ARM_DOFS]
        f, fv = self._clamped(self._finger, context.get_time())
        output.SetFromVector(np.concatenate([q, [f[0], f[0]], v, [fv[0], fv[0]]]))

    def _calc_finger(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._clamped(self._finger, context.get_time())[0])


class FingerController(LeafSystem):
    """Force-limited PD on the two finger joints toward one desired position."""

    def __init__(self, kp: float, kd: float, force_limit: float) -> None:
        super().__init__()
        self._kp, self._kd, self._limit = kp, kd, force_limit
        self.DeclareVectorInputPort("panda_state", 2 * (ARM_DOFS + 2))
        self.DeclareVectorInputPort("finger_position", 1)
        self.DeclareVectorOutputPort("finger_force", 2, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        x = self.get_input_port(0).Eval(context)
        target = self.get_input_port(1).Eval(context)[0]
        q = x[ARM_DOFS:ARM_DOFS + 2]
        v = x[2 * ARM_DOFS + 2:]
        force = self._kp * (target - q) - self._kd * v
        output.SetFromVector(np.clip(force, -self._limit, self._limit))


def make_controller_plant() -> MultibodyPlant:
    """The Panda alone (the model the inverse-dynamics controller uses)."""
    plant = MultibodyPlant(0.0)
    add_panda(plant)
    plant.Finalize()
    return plant
