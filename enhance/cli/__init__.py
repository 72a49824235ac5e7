"""Command line: ``enhance train | eval | cost | export | apply | reproduce | pretrain-task |
eval-task | lane-eval`` plus the commands other packages register under the entry-point group
``enhance.commands`` (:mod:`enhance.cli.plugins`).

Conventions (shared with ``weathergen``, see :mod:`runkit.clitypes`): exit status 1 with one
``error: <message>`` line for a runtime failure, 2 for a usage error; ``--device auto`` (CUDA when
available) everywhere; sizes as ``WIDTHxHEIGHT``; every option shows its default.
"""

from __future__ import annotations

from enhance.threads import passive_wait_policy

passive_wait_policy()  # before torch is imported

import click  # noqa: E402

from enhance.cli.enhancer import COMMANDS  # noqa: E402
from enhance.cli.plugins import ENTRY_POINT_GROUP, PluginGroup  # noqa: E402
from enhance.cli.task import task_commands  # noqa: E402


@click.group(cls=PluginGroup)
@click.version_option(package_name="weathergen-enhance")
def main() -> None:
    """Task-driven image enhancement: train, evaluate, count cost, export, apply.

    Exit status: 0 = done, 1 = the run failed (one `error:` line naming the file or problem),
    2 = usage error (bad option or argument).  Other packages add commands through the
    entry-point group `enhance.commands`."""


for _cmd in COMMANDS:
    main.add_command(_cmd)
# the task side's commands: enhance pretrain-task | eval-task | lane-eval
for _cmd in task_commands.commands.values():
    main.add_command(_cmd)
del _cmd

__all__ = ["ENTRY_POINT_GROUP", "main", "task_commands"]
