"""The real robot through franky-control, and its stand-in: ``arm`` (connect, read the state the
model uses, apply stiffness and target through franky's Cartesian impedance controller within
safety limits) and ``standin`` (franky-sim's MuJoCo FR3 behind the libfranka protocol, with a
scenario's external force on its hand and a wrist-force reading of it). Importing this package
imports neither franky nor JAX: the stand-in runs in a process of its own."""
