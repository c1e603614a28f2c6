"""ExoClinic's therapy domain: kinematics, dynamics, anthropometrics, devices, control.

numpy and the standard library only: no I/O, no web, no MuJoCo (see ENGINEERING.md).
"""
