"""The pure pipeline shared by replay and the live daemon: frames in, frames out.

``pipeline`` composes the steps, ``pairing`` pairs PD with PI samples, ``clock`` says which
periodic frames (keep-alives, RTRATE_DIAG) are due, ``setup`` compiles inputs and outputs.
"""
