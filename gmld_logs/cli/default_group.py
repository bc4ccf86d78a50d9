"""A command group with a default command: ``gmld eval OUT`` runs ``gmld eval merge OUT``."""

from __future__ import annotations

from typing import Any

from typer.core import TyperGroup


class DefaultCommandGroup(TyperGroup):
    """Arguments that do not start with one of the group's command names (or ``--help``) go
    to the command named :attr:`default`; a directory named like a command needs
    ``<group> <default> DIR``."""

    default = "merge"

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = [self.default, *args]
        return super().parse_args(ctx, args)
