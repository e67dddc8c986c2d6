"""Execution settings: controller, stopping-rule thresholds, measurement noise, solver limits."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

from nbpe import robot
from nbpe.robot import SynergyParams
from nbpe.stop_rule import Q_THRES, REASONS, WRENCH_THRESHOLD

__all__ = ["ExecConfig", "REASONS"]


@dataclasses.dataclass(frozen=True)
class ExecConfig:
    """Execution, controller and stopping-rule settings (hashable, static).

    Attributes:
      substeps: physics steps per waypoint segment (2 ms each with the scene's timestep).
      max_speed: m/s, the fastest any robot sphere may move along the nominal path (``None``:
        no limit). The C engine runs an action whose sphere centres move more than
        ``max_speed * substeps * dt`` in a segment with more substeps (``substeps`` doubled
        until it is slow enough, :func:`nbpe.execute.paced_substeps`), the same for every
        segment of it, so the hand
        meets the object slowly enough not to knock it over (an episode with
        ``EpisodeConfig.gentle`` sets it from the object: ``nbpe.gentle``). The MJX rollouts
        run each pair at its action's count too, one compiled program per count.
      lead_in: up to this many segments of approach before waypoint 0 when placing the robot
        at the pre-action configuration would penetrate an object (see
        :func:`nbpe.execute.execute_action`); 0: placed there regardless (an object in the way
        is knocked aside by the placement, before the stopping rule runs).
      settle_steps: steps holding the pre-action configuration before the action (and after the
        retract).
      hold_steps: steps holding the measured configuration after a stop (or the end) before the
        displacement at the stop is measured.
      wrench_threshold: threshold (N) on the wrench offset of eq. 11 (an episode with
        ``EpisodeConfig.gentle`` sets it from its object, at most this value:
        ``nbpe.gentle``).
      lam: lambda (m) of eq. 11, trading torque for force (the paper's 0.2 m).
      q_thres: threshold on the joint offset of eq. 10 (dimensionless, in units of sigma_q).
      joint_sigma: sigma_q (rad): standard deviation of the hand's joint measurements, the same
        for every joint (``M = diag(1 / sigma_q^2)``); :meth:`sigma_q` gives the ``[NJ]``
        vector that ``nbpe.gain`` needs as ``q_weights = 1 / sigma_q^2``.
      ft_noise_force, ft_noise_torque: standard deviation (N, N*m) of white Gaussian noise on
        each F/T sensor axis per reading (0 = noise-free; an ATI Mini45 is about 0.05 N and
        0.0025 N*m); needs ``key=``.
      joint_noise: standard deviation (rad) of white Gaussian noise on each measured hand joint
        (0 = noise-free; the paper's sigma_q is this noise level, so calibrate with
        ``joint_noise = joint_sigma``); needs ``key=``.
      reference: contact-free references of the stopping rule: ``"twin"``, the same plan
        simulated with every object moved away (its F/T readings and hand joints at the same
        step); ``"synergy"``, ``(f0, tau0)`` at the end of settling and q0(t) of eq. 12
        (see :mod:`nbpe.execute`).
      monitor: ``"substep"`` (check every physics step) or ``"waypoint"`` (end of segments).
      velocity_lead: add the servo's following-error compensation to the arm targets.
      retract: after the stop, open the hand and back out to the pre-action pose.
      solver_iterations, ls_iterations: constraint solver limits written into the model by
        :func:`nbpe.execute.build_execution_model` (the same in the C engine and MJX).
      max_geom_pairs, max_contact_points: MJX-only collision budgets (per collision function /
        per contact dimension) written by :func:`nbpe.execute.build_execution_model`; -1 =
        unlimited.
    """

    substeps: int = 25
    max_speed: float | None = None
    lead_in: int = 0
    settle_steps: int = 100
    hold_steps: int = 50
    # Calibrated in MJX on the default scene with F/T noise and joint noise = joint_sigma
    # (experiments/calibrate_thresholds.py, results in experiments/results/
    # calibrate_thresholds_cpu.md): a lower q_thres lets the joint noise alone stop actions.
    wrench_threshold: float = WRENCH_THRESHOLD
    lam: float = 0.2
    q_thres: float = Q_THRES
    joint_sigma: float = 0.03
    ft_noise_force: float = 0.0
    ft_noise_torque: float = 0.0
    joint_noise: float = 0.0
    reference: Literal["twin", "synergy"] = "twin"
    monitor: Literal["substep", "waypoint"] = "substep"
    velocity_lead: bool = True
    retract: bool = True
    solver_iterations: int = 20
    ls_iterations: int = 10
    max_geom_pairs: int = 6
    max_contact_points: int = 96

    def __post_init__(self) -> None:
        for name in ("substeps", "solver_iterations", "ls_iterations"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"ExecConfig.{name} must be a positive int, got {v!r}")
        if not isinstance(self.lead_in, int | np.integer) or self.lead_in < 0:
            raise ValueError(f"ExecConfig.lead_in must be an int >= 0, got {self.lead_in!r}")
        if not isinstance(self.settle_steps, int | np.integer) or self.settle_steps < 1:
            raise ValueError(f"ExecConfig.settle_steps must be an int >= 1, got "
                             f"{self.settle_steps!r}")
        if not isinstance(self.hold_steps, int | np.integer) or self.hold_steps < 0:
            raise ValueError(f"ExecConfig.hold_steps must be an int >= 0, got "
                             f"{self.hold_steps!r}")
        for name in ("max_geom_pairs", "max_contact_points"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or (v < 1 and v != -1):
                raise ValueError(f"ExecConfig.{name} must be a positive int or -1, got {v!r}")
        for name in ("wrench_threshold", "q_thres", "lam", "joint_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
                raise ValueError(f"ExecConfig.{name} must be positive and finite, got {v!r}")
        if self.max_speed is not None and not (isinstance(self.max_speed, int | float)
                                               and self.max_speed > 0
                                               and math.isfinite(self.max_speed)):
            raise ValueError(f"ExecConfig.max_speed must be None or positive and finite (m/s), "
                             f"got {self.max_speed!r}")
        for name in ("ft_noise_force", "ft_noise_torque", "joint_noise"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v >= 0 and math.isfinite(v)):
                raise ValueError(f"ExecConfig.{name} must be finite and >= 0, got {v!r}")
        if self.reference not in ("twin", "synergy"):
            raise ValueError(f"ExecConfig.reference must be 'twin' or 'synergy', got "
                             f"{self.reference!r}")
        if self.monitor not in ("substep", "waypoint"):
            raise ValueError(f"ExecConfig.monitor must be 'substep' or 'waypoint', got "
                             f"{self.monitor!r}")

    @property
    def noisy(self) -> bool:
        """Whether measurements carry noise (then the executors need ``key=``)."""
        return max(self.ft_noise_force, self.ft_noise_torque, self.joint_noise) > 0

    def noise_scale(self, n_hand: int = robot.N_HAND) -> np.ndarray:
        """``[3 + 3 + NJ]`` per-channel noise std of one reading (force, torque, ``n_hand``
        hand joints; default the SoftHand's 19)."""
        return np.concatenate([np.full(3, self.ft_noise_force), np.full(3, self.ft_noise_torque),
                               np.full(n_hand, self.joint_noise)]).astype(np.float32)

    def sigma_q(self, params: SynergyParams | None = None, *,
                n_hand: int | None = None) -> np.ndarray:
        """``[NJ]`` sigma_q (rad) of eq. 10 (``NJ`` from ``params`` or ``n_hand``, default 19
        hand joints)."""
        nj = (n_hand if n_hand is not None else robot.N_HAND) if params is None \
            else int(np.shape(params.E)[0])
        return np.full((nj,), self.joint_sigma, np.float32)

    def q_weights(self, params: SynergyParams | None = None) -> np.ndarray:
        """``[NJ]`` diagonal of eq. 10's ``M = diag(1 / sigma_q^2)`` (``nbpe.gain``'s
        ``q_weights``)."""
        return (1.0 / np.square(self.sigma_q(params))).astype(np.float32)
