"""Commands from other packages: the entry-point group ``enhance.commands``.

A package adds ``enhance NAME`` by registering a click command (or group) under that group::

    [project.entry-points."enhance.commands"]
    reproduce = "paper.cli:reproduce"

The entry point's name is the command's name.  Plugins are read once per invocation, and only
when needed (``enhance --help``, or a command name that is not built in).  A plugin that fails
to import, is not a click command, or clashes with a built-in command is skipped with a warning
on stderr; the other commands keep working.
"""

from __future__ import annotations

import importlib.metadata

import click

from runkit.clitypes import CLIGroup

ENTRY_POINT_GROUP = "enhance.commands"
_META_KEY = "enhance.plugin_commands"


def _warn(message: str) -> None:
    click.echo(f"warning: {message}", err=True)


def load_plugins(builtins: set[str] | frozenset[str] = frozenset()) -> dict[str, click.Command]:
    """The click commands registered under :data:`ENTRY_POINT_GROUP`, by entry-point name."""
    try:
        eps = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    except Exception as e:  # a broken installation's metadata must not break the CLI
        _warn(f"could not read the {ENTRY_POINT_GROUP!r} entry points: {e}")
        return {}
    found: dict[str, click.Command] = {}
    for ep in eps:
        where = f"enhance command plugin {ep.name!r} ({ep.value})"
        try:
            obj = ep.load()
        except Exception as e:  # noqa: BLE001 - any import error of a plugin is reported
            _warn(f"{where} could not be loaded ({type(e).__name__}: {e}); skipped")
            continue
        if not isinstance(obj, click.Command):
            _warn(f"{where} is a {type(obj).__name__}, not a click command; skipped")
            continue
        if ep.name in builtins:
            _warn(f"{where} has the name of a built-in command; skipped")
            continue
        if ep.name in found:
            _warn(f"{where}: a command {ep.name!r} is registered twice; the first is kept")
            continue
        found[ep.name] = obj
    return found


class PluginGroup(CLIGroup):
    """A :class:`CLIGroup` that also offers the commands of the ``enhance.commands`` entry
    points (read per invocation, so a test can monkeypatch ``importlib.metadata.entry_points``)."""

    def plugin_commands(self, ctx: click.Context) -> dict[str, click.Command]:
        meta = ctx.find_root().meta
        if _META_KEY not in meta:
            meta[_META_KEY] = load_plugins(frozenset(self.commands))
        return meta[_META_KEY]

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.plugin_commands(ctx)))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        builtin = super().get_command(ctx, cmd_name)
        if builtin is not None:
            return builtin  # no plugin import for the built-in commands
        return self.plugin_commands(ctx).get(cmd_name, builtin)
