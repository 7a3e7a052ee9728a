"""The 40 tasks of the embedded tabletop benchmark (tabletop.py): four LIBERO-shaped suites of ten.

Each suite stresses one axis, as LIBERO's do: Spatial (three identical red cubes, the target named by its relation
to the plate or the basket), Object (the target named by colour and shape among same-colour and same-shape
distractors), Goal (one fixed layout, ten different goals), Long (two pick-and-place sub-tasks in one
instruction). A Task is data only; tabletop.py builds its scene, lays it out and judges its sub-tasks.
"""
from dataclasses import dataclass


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
                          ("relation", landmark, rel)))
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
                          ("basket",), (("in", objs[0][0], "basket"),), ("random",)))
    return tasks


GOAL_OBJECTS = (("red_cube", "cube", "red"), ("blue_cube", "cube", "blue"),
                ("green_cylinder", "cylinder", "green"), ("yellow_cylinder", "cylinder", "yellow"))
GOAL_LAYOUT = {"red_cube": (-0.17, -0.1), "blue_cube": (0.0, -0.08), "green_cylinder": (0.17, -0.11),
               "yellow_cylinder": (-0.03, 0.12), "plate": (-0.2, 0.09), "basket": (0.17, 0.12)}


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
    return [Task("tabletop_goal", f"goal_{i}", instr, GOAL_OBJECTS, ("plate", "basket"), (sub,), ("goal",))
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
        tasks.append(Task("tabletop_long", f"long_{i}", instr, objs, ("plate", "basket"), subs, ("random",)))
    return tasks


SUITES = {"tabletop_spatial": _spatial_tasks(), "tabletop_object": _object_tasks(),
          "tabletop_goal": _goal_tasks(), "tabletop_long": _long_tasks()}
