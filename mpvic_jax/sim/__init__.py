"""Simulation: the Panda model and scenes, the variable impedance controller, the physics
backends (MJX, MuJoCo's C engine) behind one interface, the batched ``ImpedanceEnv`` and
rendering."""
