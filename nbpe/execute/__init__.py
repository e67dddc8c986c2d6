"""Executing actions in physics with the paper's stopping rule (eqs. 10-11): one action in
MuJoCo's C engine (:func:`execute_action`, the closed loop's executor) or many (action, object
pose) pairs at once in ``mujoco.mjx`` (:func:`make_mjx_rollout`, for validating the fast stop
model of :mod:`nbpe.gain` and calibrating the thresholds).

One action (``nbpe.types.Actions`` without the leading axis: ``primitive []``, ``wrist [T, 7]``,
``sigma [T]``, ``q_arm [T, n_arm]``) is executed against the *true* object, a free body with its
mass on the table. Both engines use the same model (:func:`build_execution_model`), plan and
controller (:mod:`nbpe.execute.plan`) and stopping rule (:mod:`nbpe.stop_rule`):

**Free-space segment.** The paper (§III-E) delegates the motion from the current robot state to
the pre-action state to a generic planner. Here the arm is *placed* at the pre-action
configuration ``q_arm[0]`` directly (joint positions set, velocities zeroed) with the hand in
its contact-free posture q0(0) (``nbpe.robot.hand_posture``; for poke the posture equalities
are switched on); the candidate generator guarantees that this configuration is collision-free
with the table and with what the camera saw. The robot then holds still for
``settle_steps`` physics steps.

**Controller.** Joint position control of the arm along the waypoints, ``substeps`` physics
steps per segment, and the synergy motor following sigma (:mod:`nbpe.execute.plan`).

**Stopping rule (eqs. 10-11).** At every physics step (``monitor="substep"``: a real F/T loop
runs at the control rate) or at the end of each segment (``monitor="waypoint"``) the executor
evaluates the wrench offset of eq. 11, ``||f - f0|| + ||tau - tau0|| / lambda`` from the wrist
F/T sensor, and the joint offset of eq. 10, ``||q_hand - q0||_M``, ``M = diag(1 / sigma_q^2)``.
The contact-free references come from ``ExecConfig.reference``:

- ``"twin"`` (default): the same plan is simulated once with every object removed (moved far
  away); its F/T readings and hand joints at the same step are ``(f0, tau0)(t)`` and ``q0(t)``.
  This cancels what the sensors show without contact - the hand's weight in the sensor frame,
  the inertial wrench of the moving hand, and the viscous lag of the closing fingers - which the
  static references below mistake for contact.
- ``"synergy"``: the paper's literal reading: ``(f0, tau0)`` recorded at the end of settling,
  ``q0(t)`` the synergy model's contact-free configuration of eq. 12 (``hand_posture``).

The action stops in the first segment ``t`` during which either offset passes its threshold:
``stop_time = t`` (the fast model's ``s(a, i)`` is the first waypoint whose configuration
overlaps the object, i.e. the end of the segment in which contact starts). Waypoint 0 (the
pre-action pose after settling) is evaluated too, so a configuration already in contact stops
at ``t = 0``. If both offsets pass in the same step, the reason is ``"wrench"``. Without a stop
the action completes: ``stop_time = T``.

**After the action.** The arm holds its measured configuration (``hold_steps``), which is when
the displacement *at the stop* is measured; then (``retract=True``) the hand is opened (tendon
slack) and the arm backs out along the executed waypoints to the pre-action pose and settles;
the object stays where it was pushed. Displacement = position (m) and rotation angle (rad)
between the object's pose before the arm was placed and at the end.

**Contact parameters.** The scene's defaults (MuJoCo's soft contacts, ``solref = (0.02, 1)``)
and the robot's compliance keep a 0.35 kg mug from being flung at the default speed
(``substeps = 25`` x 2 ms per waypoint, about 0.1 m/s along a 0.15 m, 32-waypoint path).

**Why compliant contacts mostly stop on the wrench.** The hand's finger joints carry an armature
of 0.002 kg m^2 (``assets/robot``), about 5 kg of reflected mass at a 2 cm lever, so a finger
that meets the object produces a wrist wrench spike within a step, growing with the approach
speed, long before the finger deflects by a few sigma_q.

**Measurement noise** (optional, ``ft_noise_*``, ``joint_noise``) is white Gaussian noise on
what the stopping rule reads; the references (twin) are noise-free model predictions.

Modules: :mod:`~nbpe.execute.config` (:class:`ExecConfig`), :mod:`~nbpe.execute.model` (the
model and its addresses), :mod:`~nbpe.execute.plan`, :mod:`~nbpe.execute.c_engine`,
:mod:`~nbpe.execute.mjx_engine`. Comparing physics with the fast model is
:mod:`nbpe.validation`.
"""

from nbpe.execute.c_engine import (
    ExecutionResult,
    StartBlocked,
    execute_action,
    executed_sweep,
    paced_substeps,
)
from nbpe.execute.config import REASONS, ExecConfig
from nbpe.execute.mjx_engine import MjxRolloutResult, make_mjx_rollout
from nbpe.execute.model import build_execution_model

__all__ = [
    "ExecConfig",
    "ExecutionResult",
    "MjxRolloutResult",
    "REASONS",
    "StartBlocked",
    "build_execution_model",
    "execute_action",
    "executed_sweep",
    "make_mjx_rollout",
    "paced_substeps",
]
