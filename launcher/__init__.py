"""The launcher: starts and supervises the dyngrasp stack, runs one grasp, evaluates it
and writes the result (``python launch.py``; the command line is :mod:`launcher.cli`)."""
