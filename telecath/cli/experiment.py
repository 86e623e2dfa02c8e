"""``telecath experiment <name>``: the haptic contact experiment and the paper's path experiments."""

from __future__ import annotations

import argparse

from telecath.cli.loop_flags import add_demo_loop_arguments, demo_loop_argv
from telecath.core.errors import UserError
from telecath.experiments import contact as _contact
from telecath.experiments import paths as _paths
from transport.flags import rate_from_args


def _add_contact_arguments(parser: argparse.ArgumentParser) -> None:
    _contact.add_contact_arguments(parser)
    add_demo_loop_arguments(parser)  # the two site processes' loop timing, as on telecath demo


def _run_contact(args: argparse.Namespace) -> int:
    site_loop_argv = demo_loop_argv(args, rate_from_args(args))  # a bad value stops it before any site starts
    return _contact.run_contact(args, site_loop_argv)


EXPERIMENTS = {
    "contact": (_add_contact_arguments, _run_contact,
                "push the catheter into a simulated tissue wall and hold; report stability and transparency"),
    "paths": (_paths.add_arguments, _paths.run, "the paper's approaching and path-tracking tests, optionally swept over impairments"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=type(parser))
    for name, (add, run_fn, help_text) in EXPERIMENTS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(_experiment=run_fn)


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_experiment", None)
    if fn is None:
        raise UserError(f"experiment: name one of {', '.join(EXPERIMENTS)}")
    return fn(args)
