"""The 40 tasks of the embedded tabletop benchmark (tabletop.py): four LIBERO-shaped suites of ten.

Each suite stresses one axis, as LIBERO's do: Spatial (three identical red cubes, the target named by its relation
to the plate or the basket), Object (the target named by colour and shape among same-colour and same-shape
distractors), Goal (one fixed layout, ten different goals), Long (two pick-and-place sub-tasks in one
instruction). A Task is data only; tabletop.py builds its scene, lays it out and judges its sub-tasks.
"""
from dataclasses import dataclass, field


COLORS = {"red": (0.9, 0.08, 0.08), "green": (0.1, 0.75, 0.15), "blue": (0.1, 0.25, 0.95),
          "yellow": (0.95, 0.85, 0.1), "magenta": (0.85, 0.1, 0.8), "cyan": (0.1, 0.85, 0.9)}


@dataclass(frozen=True)
class Task:
    suite: str  # suite name
    name: str  # short task id
    instruction: str  # the language instruction
    objects: tuple  # ((name, shape, colour), ...) movable objects
    receptacles: tuple  # subset of ("plate", "basket")
    subtasks: tuple  # ((kind, object, destination), ...), kind in on/in/stack/push/lift
    layout: tuple  # ("random",) | ("relation", landmark, relation) | ("goal",)
    scene: dict = field(default_factory=dict, hash=False)  # {name: (x, y)} nominal scene (m), layouts="libero"


# ----------------------------------------------------------------------------- nominal scenes (layouts="libero")
# One scene per task, {name: (x, y)} in metres, as LIBERO's BDDL files fix one scene per task and perturb it a few
# centimetres (tabletop.libero_layout). Spatial, Object and Long: drawn once by tabletop.random_layout on the seed
# stream [suite, task, 2, k], rounded to 5 mm, and of the first 100 draws (400 for Long) the one whose perturbation
# boxes keep the task's rule most often; Goal: GOAL_SCENE, one shared layout (below). Written down
# here so that they never change; tests/test_tabletop.py checks every rule on them.
SCENES = {
    "spatial_0": {"plate": (0.04, 0.15), "basket": (-0.09, -0.12), "cube_a": (-0.15, 0.14),
                  "cube_b": (0.185, -0.185), "cube_c": (0.185, 0.035)},
    "spatial_1": {"plate": (0.005, 0.15), "basket": (-0.17, -0.145), "cube_a": (0.2, 0.165),
                  "cube_b": (0.205, -0.13), "cube_c": (-0.195, 0.15)},
    "spatial_2": {"plate": (-0.185, 0.08), "basket": (0.05, -0.13), "cube_a": (-0.175, -0.105),
                  "cube_b": (-0.005, 0.15), "cube_c": (0.195, 0.08)},
    "spatial_3": {"plate": (-0.19, -0.025), "basket": (0.145, -0.125), "cube_a": (-0.2, 0.175),
                  "cube_b": (0.21, 0.12), "cube_c": (-0.005, 0.175)},
    "spatial_4": {"plate": (0.035, -0.135), "basket": (0.055, 0.145), "cube_a": (-0.175, 0.15),
                  "cube_b": (-0.2, -0.085), "cube_c": (0.215, -0.025)},
    "spatial_5": {"plate": (-0.19, -0.12), "basket": (-0.08, 0.125), "cube_a": (0.165, 0.125),
                  "cube_b": (0.215, -0.18), "cube_c": (0.01, -0.105)},
    "spatial_6": {"plate": (0.07, -0.025), "basket": (-0.145, 0.13), "cube_a": (-0.13, -0.095),
                  "cube_b": (0.095, 0.145), "cube_c": (0.185, -0.18)},
    "spatial_7": {"plate": (0.18, 0.035), "basket": (-0.16, -0.145), "cube_a": (-0.155, 0.085),
                  "cube_b": (0, 0.19), "cube_c": (0.21, -0.16)},
    "spatial_8": {"plate": (-0.185, -0.15), "basket": (0.175, 0.13), "cube_a": (-0.015, -0.02),
                  "cube_b": (-0.205, 0.165), "cube_c": (0.195, -0.14)},
    "spatial_9": {"plate": (0.175, 0.14), "basket": (-0.155, -0.14), "cube_a": (0.025, 0.015),
                  "cube_b": (0.08, -0.17), "cube_c": (-0.12, 0.14)},
    "object_0": {"basket": (-0.16, -0.125), "red_cube": (0.18, -0.17), "red_cylinder": (0.05, 0.035),
                 "green_cube": (-0.1, 0.18), "yellow_cylinder": (0.22, 0.17)},
    "object_1": {"basket": (0.16, 0.125), "green_cube": (-0.135, 0.16), "green_cylinder": (0.005, -0.035),
                 "blue_cube": (-0.13, -0.18), "magenta_cylinder": (0.22, -0.115)},
    "object_2": {"basket": (0.055, -0.13), "blue_cube": (0.005, 0.185), "blue_cylinder": (-0.165, -0.125),
                 "yellow_cube": (-0.22, 0.105), "cyan_cylinder": (0.215, 0.125)},
    "object_3": {"basket": (0.07, -0.135), "yellow_cube": (-0.145, 0.09), "yellow_cylinder": (-0.215, -0.1),
                 "magenta_cube": (0.21, 0.06), "red_cylinder": (0.04, 0.185)},
    "object_4": {"basket": (0.17, -0.145), "magenta_cube": (-0.025, 0.085), "magenta_cylinder": (0.16, 0.115),
                 "cyan_cube": (-0.225, 0.13), "green_cylinder": (-0.135, -0.1)},
    "object_5": {"basket": (0.14, 0.145), "red_cylinder": (-0.175, 0.095), "red_cube": (0.165, -0.15),
                 "green_cylinder": (-0.195, -0.155), "yellow_cube": (-0.04, -0.065)},
    "object_6": {"basket": (-0.14, 0.135), "green_cylinder": (-0.2, -0.09), "green_cube": (0.195, 0.125),
                 "blue_cylinder": (-0.025, -0.12), "magenta_cube": (0.17, -0.19)},
    "object_7": {"basket": (-0.18, 0.075), "blue_cylinder": (0.055, 0.1), "blue_cube": (0.09, -0.18),
                 "yellow_cylinder": (-0.18, -0.16), "cyan_cube": (0.21, -0.015)},
    "object_8": {"basket": (-0.085, 0.15), "yellow_cylinder": (0.205, 0.005), "yellow_cube": (-0.145, -0.11),
                 "magenta_cylinder": (0.145, -0.175), "red_cube": (0.165, 0.195)},
    "object_9": {"basket": (-0.135, -0.15), "cyan_cylinder": (0.225, -0.14), "cyan_cube": (-0.2, 0.17),
                 "red_cylinder": (0.07, -0.025), "blue_cube": (0.19, 0.155)},
    "long_0": {"plate": (-0.025, 0.16), "basket": (-0.125, -0.06), "red_cube": (0.205, 0.155),
              "blue_cylinder": (0.09, -0.165), "green_cube": (-0.215, 0.18), "red_cylinder": (0.215, -0.025)},
    "long_1": {"plate": (-0.05, -0.135), "basket": (-0.11, 0.135), "green_cube": (0.21, 0.005),
              "yellow_cylinder": (0.16, 0.185), "blue_cube": (0.17, -0.19), "green_cylinder": (-0.215, -0.065)},
    "long_2": {"plate": (0.115, 0.015), "basket": (-0.165, 0.095), "blue_cube": (0.165, 0.19),
              "red_cylinder": (-0.205, -0.19), "magenta_cube": (0.175, -0.165), "blue_cylinder": (-0.02, -0.11)},
    "long_3": {"plate": (0.04, 0.06), "basket": (-0.17, -0.105), "yellow_cube": (0.04, -0.17),
              "green_cylinder": (-0.195, 0.19), "cyan_cube": (0.2, 0.155), "yellow_cylinder": (0.205, -0.1)},
    "long_4": {"plate": (0.085, 0.155), "basket": (-0.16, 0.13), "magenta_cube": (0.2, -0.18),
              "cyan_cylinder": (0.055, -0.065), "red_cube": (-0.155, -0.185), "magenta_cylinder": (0.215, 0.015)},
    "long_5": {"plate": (-0.01, -0.035), "basket": (0.16, 0.125), "red_cylinder": (-0.14, -0.185),
              "blue_cube": (0.14, -0.135), "yellow_cylinder": (-0.09, 0.14), "red_cube": (-0.21, -0.01)},
    "long_6": {"plate": (0.03, 0.115), "basket": (-0.12, -0.09), "green_cylinder": (0.185, 0.01),
              "yellow_cube": (-0.185, 0.14), "magenta_cylinder": (0.085, -0.19), "green_cube": (0.2, 0.185)},
    "long_7": {"plate": (-0.165, 0.16), "basket": (0.16, 0.105), "cyan_cylinder": (-0.105, -0.005),
              "red_cube": (0.05, -0.115), "magenta_cylinder": (-0.18, -0.19), "cyan_cube": (0.215, -0.185)},
    "long_8": {"plate": (0.05, 0.07), "basket": (-0.135, -0.11), "blue_cylinder": (0.095, -0.19),
              "magenta_cube": (-0.14, 0.11), "red_cylinder": (0.19, -0.05), "blue_cube": (0.21, 0.145)},
    "long_9": {"plate": (0.07, -0.095), "basket": (0.17, 0.15), "yellow_cylinder": (-0.055, 0.14),
              "green_cube": (-0.22, 0.03), "blue_cylinder": (-0.115, -0.16), "yellow_cube": (0.225, -0.185)},
}


# ----------------------------------------------------------------------------- tasks
def _spatial_tasks():
    rows = [("plate", "left", "plate"), ("plate", "right", "plate"), ("plate", "front", "basket"),
            ("plate", "behind", "basket"), ("basket", "left", "basket"), ("basket", "right", "plate"),
            ("basket", "front", "plate"), ("basket", "behind", "basket"), ("plate", "between", "plate"),
            ("basket", "between", "basket")]
    words = {"left": "left of", "right": "right of", "front": "in front of", "behind": "behind"}
    tasks = []
    for i, (landmark, rel, dest) in enumerate(rows):
        where = "between the plate and the basket" if rel == "between" else f"{words[rel]} the {landmark}"
        place = "on the plate" if dest == "plate" else "in the basket"
        objs = (("cube_a", "cube", "red"), ("cube_b", "cube", "red"), ("cube_c", "cube", "red"))
        tasks.append(Task("tabletop_spatial", f"spatial_{i}", f"pick up the cube {where} and place it {place}",
                          objs, ("plate", "basket"), (("on" if dest == "plate" else "in", "cube_a", dest),),
                          ("relation", landmark, rel), SCENES[f"spatial_{i}"]))
    return tasks


def _object_tasks():
    targets = [("red", "cube"), ("green", "cube"), ("blue", "cube"), ("yellow", "cube"), ("magenta", "cube"),
               ("red", "cylinder"), ("green", "cylinder"), ("blue", "cylinder"), ("yellow", "cylinder"),
               ("cyan", "cylinder")]
    names = list(COLORS)
    tasks = []
    for i, (col, shape) in enumerate(targets):
        other_shape = "cylinder" if shape == "cube" else "cube"
        c2, c3 = names[(names.index(col) + 1) % 6], names[(names.index(col) + 3) % 6]
        objs = ((f"{col}_{shape}", shape, col), (f"{col}_{other_shape}", other_shape, col),  # same colour
                (f"{c2}_{shape}", shape, c2), (f"{c3}_{other_shape}", other_shape, c3))  # same shape, other
        tasks.append(Task("tabletop_object", f"object_{i}", f"put the {col} {shape} in the basket", objs,
                          ("basket",), (("in", objs[0][0], "basket"),), ("random",), SCENES[f"object_{i}"]))
    return tasks


GOAL_OBJECTS = (("red_cube", "cube", "red"), ("blue_cube", "cube", "blue"),
                ("green_cylinder", "cylinder", "green"), ("yellow_cylinder", "cylinder", "yellow"))
GOAL_LAYOUT = {"red_cube": (-0.17, -0.1), "blue_cube": (0.0, -0.08), "green_cylinder": (0.17, -0.11),
               "yellow_cylinder": (-0.03, 0.12), "plate": (-0.2, 0.09), "basket": (0.17, 0.12)}
# layouts="libero": the same four objects and two receptacles, spaced so that their boxes fit (GOAL_LAYOUT, the
# random protocol's, sits on its distance limits)
GOAL_SCENE = {"red_cube": (-0.2, -0.16), "blue_cube": (0, -0.16), "green_cylinder": (0.2, -0.16),
              "yellow_cylinder": (-0.03, 0.03), "plate": (-0.19, 0.12), "basket": (0.18, 0.13)}


def _goal_tasks():
    rows = [("put the red cube on the plate", ("on", "red_cube", "plate")),
            ("put the red cube in the basket", ("in", "red_cube", "basket")),
            ("put the blue cube on the plate", ("on", "blue_cube", "plate")),
            ("put the blue cube in the basket", ("in", "blue_cube", "basket")),
            ("put the green cylinder on the plate", ("on", "green_cylinder", "plate")),
            ("put the green cylinder in the basket", ("in", "green_cylinder", "basket")),
            ("stack the red cube on the blue cube", ("stack", "red_cube", "blue_cube")),
            ("stack the blue cube on the red cube", ("stack", "blue_cube", "red_cube")),
            ("push the blue cube to the front of the table", ("push", "blue_cube", "front")),
            ("pick up the green cylinder", ("lift", "green_cylinder", ""))]
    return [Task("tabletop_goal", f"goal_{i}", instr, GOAL_OBJECTS, ("plate", "basket"), (sub,), ("goal",),
                 GOAL_SCENE)
            for i, (instr, sub) in enumerate(rows)]


def _long_tasks():
    rows = [(("red", "cube"), "basket", ("blue", "cylinder"), "plate"),
            (("green", "cube"), "plate", ("yellow", "cylinder"), "basket"),
            (("blue", "cube"), "basket", ("red", "cylinder"), "plate"),
            (("yellow", "cube"), "plate", ("green", "cylinder"), "basket"),
            (("magenta", "cube"), "basket", ("cyan", "cylinder"), "plate"),
            (("red", "cylinder"), "plate", ("blue", "cube"), "basket"),
            (("green", "cylinder"), "basket", ("yellow", "cube"), "plate"),
            (("cyan", "cylinder"), "plate", ("red", "cube"), "basket"),
            (("blue", "cylinder"), "basket", ("magenta", "cube"), "plate"),
            (("yellow", "cylinder"), "plate", ("green", "cube"), "basket")]
    names = list(COLORS)
    tasks = []
    for i, (a, da, b, db) in enumerate(rows):
        used = {a[0], b[0]}
        free = [c for c in names if c not in used]
        objs = ((f"{a[0]}_{a[1]}", a[1], a[0]), (f"{b[0]}_{b[1]}", b[1], b[0]),
                (f"{free[i % len(free)]}_{a[1]}", a[1], free[i % len(free)]),  # same shape as the first target
                (f"{a[0]}_{b[1]}", b[1], a[0]))  # same colour as the first target
        place = {"plate": "on the plate", "basket": "in the basket"}
        instr = f"put the {a[0]} {a[1]} {place[da]} and then put the {b[0]} {b[1]} {place[db]}"
        subs = (("on" if da == "plate" else "in", objs[0][0], da), ("on" if db == "plate" else "in", objs[1][0], db))
        tasks.append(Task("tabletop_long", f"long_{i}", instr, objs, ("plate", "basket"), subs, ("random",),
                          SCENES[f"long_{i}"]))
    return tasks


SUITES = {"tabletop_spatial": _spatial_tasks(), "tabletop_object": _object_tasks(),
          "tabletop_goal": _goal_tasks(), "tabletop_long": _long_tasks()}
