"""The ``exotune`` command line, built from the command modules of this package.

One module per concept; they share :mod:`.common` (consoles, usage errors, JSON, the
database) and never import each other (tests/cli/test_cli_layering.py):

- :mod:`.simulation` ``simulate``, ``demo``; :mod:`.thresholds` ``evaluate``, ``train``;
  :mod:`.tuning` ``tune``; :mod:`.misalignment` ``map fit|apply`` (trial files, no database)
- :mod:`.serve` ``serve``, ``worker``; :mod:`.admin` ``db upgrade``, ``users``, ``audit``,
  ``server-key``
- :mod:`.subjects` ``subjects create|list|show``
- :mod:`.archive` ``export``, ``import`` (one subject as a zip); :mod:`.trial_import`
  ``import-trials``; :mod:`.trial_export` ``export-trials``, ``export-cohort``;
  :mod:`.report` ``report``
- :mod:`.device` ``device run|simulate`` (the client on the exoskeleton); :mod:`.conformance`
  ``device conformance`` (the kit a device implementation is run against)

Every command prints a readable rich table on a terminal, or with ``--json`` one JSON
document on stdout (shapes in docs/cli.md). Errors a user can cause (bad files, bad options)
print one ``error: …`` line on stderr and exit 2.
"""

from __future__ import annotations

import typer

from .admin import audit_app, db_app, server_key_cmd, users_app
from .archive import export_cmd, import_cmd
from .conformance import conformance_cmd
from .device import device_app
from .misalignment import map_app
from .report import report_cmd
from .serve import serve_cmd, worker
from .simulation import demo, simulate
from .subjects import subjects_app
from .thresholds import evaluate_cmd, train
from .trial_export import export_cohort_cmd, export_trials_cmd
from .trial_import import import_trials_cmd
from .tuning import tune_cmd

__all__ = ["app"]

app = typer.Typer(
    help="exotune: personalized locomotion-transition detection for lower-limb exoskeletons.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# `exotune --help` lists the commands in panels, in this order: what a newcomer runs first,
# then a researcher's files, tuning, the device, and administration. Within a panel typer lists
# single commands before command groups.
START, DATA, TUNING, DEVICE, ADMIN = (
    "Start here",
    "Data: trials, subjects, reports",
    "Thresholds and tuning",
    "Devices",
    "Administration",
)
app.command("serve", rich_help_panel=START)(serve_cmd)
app.command("demo", rich_help_panel=START)(demo)
app.command("simulate", rich_help_panel=START)(simulate)
app.command("import-trials", rich_help_panel=DATA)(import_trials_cmd)  # docs/import.md
app.command("export-trials", rich_help_panel=DATA)(export_trials_cmd)  # docs/export.md
app.command("export-cohort", rich_help_panel=DATA)(export_cohort_cmd)
app.command("report", rich_help_panel=DATA)(report_cmd)  # PDF or HTML (docs/report.md)
app.command("export", rich_help_panel=DATA)(export_cmd)  # one subject as a zip (docs/cli.md)
app.command("import", rich_help_panel=DATA)(import_cmd)
app.add_typer(subjects_app, name="subjects", rich_help_panel=DATA)  # as /api/v1/subjects
app.command("evaluate", rich_help_panel=TUNING)(evaluate_cmd)
app.command("tune", rich_help_panel=TUNING)(tune_cmd)
app.command("train", rich_help_panel=TUNING)(train)
app.add_typer(map_app, name="map", rich_help_panel=TUNING)
device_app.command("conformance")(conformance_cmd)  # docs/device-channel.md, section 7
app.add_typer(device_app, name="device", rich_help_panel=DEVICE)
app.command("server-key", rich_help_panel=DEVICE)(server_key_cmd)  # devices are provisioned with it
app.add_typer(users_app, name="users", rich_help_panel=ADMIN)
app.add_typer(audit_app, name="audit", rich_help_panel=ADMIN)
app.add_typer(db_app, name="db", rich_help_panel=ADMIN)
app.command("worker", rich_help_panel=ADMIN)(worker)  # Celery worker (docs/deployment.md)
