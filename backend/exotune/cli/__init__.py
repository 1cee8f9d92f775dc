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
- :mod:`.device` ``device run|simulate`` (the client on the exoskeleton)

Every command prints a readable rich table on a terminal, or with ``--json`` one JSON
document on stdout (shapes in docs/cli.md). Errors a user can cause (bad files, bad options)
print one ``error: …`` line on stderr and exit 2.
"""

from __future__ import annotations

import typer

from .admin import audit_app, db_app, server_key_cmd, users_app
from .archive import export_cmd, import_cmd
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
# Registered in the order `exotune --help` lists them.
app.add_typer(map_app, name="map")
app.add_typer(db_app, name="db")
app.add_typer(users_app, name="users")
app.add_typer(audit_app, name="audit")
app.add_typer(subjects_app, name="subjects")  # as /api/v1/subjects (docs/cli.md)
app.command("server-key")(server_key_cmd)  # the public key devices are provisioned with
app.command("worker")(worker)  # Celery worker for tuning jobs (docs/deployment.md)
app.add_typer(device_app, name="device")
app.command("export")(export_cmd)  # one subject as a zip (docs/cli.md)
app.command("export-trials")(export_trials_cmd)  # trial files (docs/export.md)
app.command("export-cohort")(export_cohort_cmd)
app.command("import")(import_cmd)
app.command("import-trials")(import_trials_cmd)  # recorded trial files (docs/import.md)
app.command("report")(report_cmd)  # one subject's report, PDF or HTML (docs/report.md)
app.command("simulate")(simulate)
app.command("evaluate")(evaluate_cmd)
app.command("train")(train)
app.command("tune")(tune_cmd)
app.command("demo")(demo)
app.command("serve")(serve_cmd)
