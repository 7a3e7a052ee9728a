"""Where did the gripper go, and how far did its grasp get? sim_eval.py's protocol with the approach and grasp records.

The grounding question (is the named object the one the arm goes to?) and the grasp failures (does it pinch the
object, then let go?) need more than a success rate. This runs sim_eval.py's protocol unchanged (its flags,
episodes, init states, seeds, noise, workers and results JSON: the same success and steps, episode by episode) on
TrackedTabletopEnv, a TabletopEnv that also records, each step, where the eef went over the objects, and adds per
episode (approach(); LIBERO episodes and episodes whose simulator failed to build or reset record null):
  reached    "target" | "other" | "none": the first object whose center came within REACH_XY of the eef
             horizontally (REACH_PUSH on push tasks) while the eef was below REACH_Z above its base; "target" is the
             first sub-task's object
  target_cm  the closest horizontal approach to the target while that low (cm)
  grasp      pick tasks (all but push): how far the grasp of the target got, a GRASP_STAGES name: far, over
             (lowered within REACH_XY of it), closed (the gripper commanded closed there), pinched (both fingers on
             its sides), lifted (2.5 cm, while pinched)
  low_cm     the lowest eef height above the target's base while within REACH_XY of it (cm; the expert grasps at
             tabletop.GRASP_Z = 5 cm)
  let_go     pick tasks: the gripper was commanded open while it pinched the target, before ever lifting it
  pinch_cm   the eef's horizontal offset from the target's center at the first pinch (cm; the expert's is centred)
and per suite "approach" (sim/results_format.approach_summary): the counts and the medians. The results format,
its checks, the printed table and analysis/results.py's approach and grasp tables read these fields; the files
written before this moved out of sim_eval.py carry the same fields from sim_eval.py itself.

    python -m analysis.approach_eval --ckpt lfm.ckpt --workers 2 --json results/sim/xsvla.json
    python -m analysis.approach_eval --ckpt runs/spatial100.ckpt --suite tabletop_spatial --seed 10
    python -m analysis.approach_eval --policy expert --suite tabletop_all   # the scripted expert's approach
"""
import sys
from dataclasses import dataclass

import numpy as np

import sim_eval
from sim import tabletop
from sim.results_format import GRASP_STAGES, approach_summary
from sim.tabletop import HALF

REACH_XY, REACH_PUSH, REACH_Z = 0.03, HALF + 0.025, 2 * HALF + 0.035  # reached: eef within 3 cm of the object's
# center (7 cm for push tasks: the expert pushes from behind), below pregrasp height above its base
FIELDS = ("reached", "target_cm", "grasp", "low_cm", "let_go", "pinch_cm")  # approach()'s keys: one episode's record


class TrackedTabletopEnv(tabletop.TabletopEnv):
    """TabletopEnv that also tracks, after every step, the approach to the first sub-task's object and the stages
    of its grasp. It only reads the simulator: the same actions give the same states, success and failure reason."""

    def reset(self, seed=None, options=None):
        out = super().reset(seed=seed, options=options)
        self.first_reached, self.closest_target = None, np.inf
        self.grip, self.grasp_stage, self.lowest_over, self.let_go, self._pinched = -1.0, 0, np.inf, False, False
        self.pinch_xy = np.inf  # eef's horizontal offset from the first object's center when first pinched
        return out

    def step(self, action):
        out = super().step(action)  # validates the action
        self.grip = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[6], -1.0, 1.0))  # as executed
        self._track_approach(self._finger_contacts())
        return out

    def _track_approach(self, touching):
        """Where the gripper went, for the grounding analysis: the first object whose center came within REACH_XY
        of the eef (horizontally; REACH_PUSH for push tasks) while the eef was below REACH_Z above its base, and the
        closest horizontal approach to the first sub-task's object while that low. Judged on current positions.
        For a pick (every kind but push) also how far the grasp of that object got (GRASP_STAGES: lowered over it
        within REACH_XY, the gripper commanded closed (> 0) there, pinched by both fingers from the sides (standing
        at least its width less 1 cm apart: fingers closed on its top face touch it too, and hold nothing), lifted
        2.5 cm), whether the gripper was commanded open while it pinched the object before ever lifting it ("let go"),
        and the lowest eef height above its base while within REACH_XY."""
        (kind, first, _), eef = self.task.subtasks[0], self.data.qpos[:3]
        reach = REACH_PUSH if kind == "push" else REACH_XY
        for n in self.names:
            p = self.data.xpos[self.body[n]]
            dist = float(np.linalg.norm(eef[:2] - p[:2]))
            if n == first and dist < REACH_XY:
                self.lowest_over = min(self.lowest_over, eef[2] - p[2] + HALF)
            if eef[2] - p[2] + HALF > REACH_Z:
                continue
            if n == first:
                self.closest_target = min(self.closest_target, dist)
                if dist < REACH_XY:
                    self.grasp_stage = max(self.grasp_stage, 2 if self.grip > 0 else 1)
            if self.first_reached is None and dist < reach:
                self.first_reached = n
        # the pads' inner faces stand at -+ opening: both on it and about its width apart = pinched from the sides
        sides = self.data.qpos[4] + self.data.qpos[5] > 2 * HALF - 0.01
        pinched = len(touching.get(first, ())) == 2 and sides
        if pinched and not np.isfinite(self.pinch_xy):
            self.pinch_xy = float(np.linalg.norm(eef[:2] - self.data.xpos[self.body[first]][:2]))
        if pinched:  # lifted as in TabletopEnv's first_lifted
            self.grasp_stage = max(self.grasp_stage, 4 if self.data.xpos[self.body[first]][2] > HALF + 0.025 else 3)
        if self.grasp_stage == 3 and self.grip <= 0 and (pinched or self._pinched):  # opened on it, not yet lifted
            self.let_go = True
        self._pinched = pinched

    def approach(self):
        """{"reached": "target" | "other" | "none", "target_cm": closest approach to the first sub-task's object in
        cm (null if the eef never came low), "grasp": a GRASP_STAGES name (null for push tasks), "low_cm": the
        lowest eef height above that object's base while within REACH_XY of it, in cm (null if never; the expert
        grasps at GRASP_Z = 5 cm), "pinch_cm": the eef's horizontal offset from its center when the fingers first
        pinched it, in cm (null if never; the expert pinches centred), "let_go": opened the gripper on it before ever
        lifting it (null for push)}: did the arm go to the named object first (grounding), and did it grasp it?"""
        kind, first, _ = self.task.subtasks[0]
        reached = "none" if self.first_reached is None else "target" if self.first_reached == first else "other"
        cm = lambda v: None if not np.isfinite(v) else round(100 * float(v), 2)
        return {"reached": reached, "target_cm": cm(self.closest_target),
                "grasp": None if kind == "push" else GRASP_STAGES[self.grasp_stage], "low_cm": cm(self.lowest_over),
                "pinch_cm": cm(self.pinch_xy),
                "let_go": None if kind == "push" else bool(self.let_go)}


@dataclass
class ApproachEvalConfig(sim_eval.EvalConfig):
    prog = "-m analysis.approach_eval"

    def env_class(self) -> type:
        return TrackedTabletopEnv

    def episode_fields(self, env) -> dict:
        return env.approach() if isinstance(env, TrackedTabletopEnv) else dict.fromkeys(FIELDS)

    def suite_fields(self, records: list[dict]) -> dict:
        return {"approach": approach_summary(records)}

    def __post_init__(self):
        super().__post_init__()
        self.json = self.json or f"runs/sim_eval/{self.suite}_{self.policy}_approach.json"


def main(argv: list[str] | None = None) -> dict | None:
    argv = sys.argv[1:] if argv is None else argv
    return sim_eval.run_eval(ApproachEvalConfig.from_args(argv), argv)


if __name__ == "__main__":
    main()
