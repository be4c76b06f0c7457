"""The training CLI behind ``python -m sfjax.train`` (sfjax/train.py is its entry point).

compose.py       the config: schema from the dataclasses, composition, checks, ``Setup``
loop.py          the stage / chunk loop of one run (``Loop``), its rows and checkpoints
resume.py        continuing a run directory, and stopping on SIGTERM / SIGINT
compile_ahead.py the background compiler of a stage's programs
memory.py        the TrainState's size against the device's memory
"""
