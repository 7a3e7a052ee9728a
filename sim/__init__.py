"""The embedded MuJoCo benchmark (40 tabletop tasks, scripted operators, recorder) and its LIBERO twin: what
sim_eval.py drives and lfm.py trains on. Imports only xsvla/."""
