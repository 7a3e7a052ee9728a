"""The method's helpers that the five paper scripts import: backbone, teacher, augmentations, the LeRobot format,
process setup and the one flag parser. Nothing here imports the scripts, the benchmark or the analysis tools."""
