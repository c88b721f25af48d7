"""The realism profile of a run (issue 13): the named profiles and the one of a command
line (``--ideal`` / ``--realism`` / ``launcher.cli.DEFAULT_PROFILE``, ``--realism-off``,
``--no-online-updates``)."""

from __future__ import annotations

import argparse

from models.realism import Realism, RealismError

#: the named profiles. "ideal" is the world before issue 13: every effect of the world
#: off, the planner's online updates (Sec. 4.3, a pipeline switch) on.
PROFILES = {"realism": Realism.default(), "ideal": Realism.ideal()}

#: a namespace without the launcher's profile options gets the services' default world
FALLBACK_PROFILE = "ideal"


def profile_name(profile: Realism) -> str:
    """"realism", "ideal" (``PROFILES``) or "custom" for any other profile."""
    return next((n for n, p in PROFILES.items() if p == profile), "custom")


def parse_effect(text: str) -> str:
    """One ``--realism-off`` name, validated against ``Realism.switches()``."""
    try:
        Realism.default().without(text)
    except RealismError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def realism_profile(args: argparse.Namespace) -> Realism:
    """The run's profile: ``args.profile`` ("ideal" / "realism"), then the effects of
    ``args.realism_off`` and ``args.no_online_updates`` off. ``args.realism`` when it is
    a profile already (``launcher.cli.main`` sets it)."""
    if isinstance(getattr(args, "realism", None), Realism):
        return args.realism
    base = PROFILES[getattr(args, "profile", None) or FALLBACK_PROFILE]
    off = list(getattr(args, "realism_off", None) or [])
    if getattr(args, "no_online_updates", False):
        off.append("object.online_updates")
    return base.without(*off)
