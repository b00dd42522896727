"""The `tread` command line, one module per command group: run (relabel, its stages, export, demo, the
request cache), training (mix, remix, finetune), data (eval, report, sample-data, convert, stats), models
(model cards, serve, doctor) and hooks; common holds the app, its groups and what the commands share.
Importing a group's module registers its commands."""

# isort: off
# In the order `tread --help` lists their commands.
from tread_local.cli import run, training, data, models, hooks  # noqa: F401 - registers the commands

# isort: on
from tread_local.cli.common import app

__all__ = ["app"]
