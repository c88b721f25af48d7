"""Replay of one service against a run's recorded messages (issue 19): :mod:`replay.core`."""
