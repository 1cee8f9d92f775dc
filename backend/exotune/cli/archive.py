"""``exotune export`` and ``exotune import``: one subject as a portable zip (docs/cli.md).

Like the other server commands they call the services in one transaction on the
configured database (:func:`~exotune.cli.common.database`), never the HTTP API. The
server stack is imported inside each command, so that the other commands start without it.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .common import UsageError, database, stdout, subject_code, user_errors

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    from ..server.services.archive_signature import SignatureCheck


def export_cmd(
    subject: Annotated[
        str, typer.Option("--subject", help="The subject's code.", show_default=False)
    ],
    out: Annotated[Path, typer.Option("--out", help="The zip file to write.", show_default=False)],
) -> None:
    """Write one subject as a zip: sessions, samples, labels, sets, jobs, audit, signed.

    The manifest is signed with this server's key (manifest.sig).
    """
    from ..server.db.engine import transaction
    from ..server.services.archive import export_subject
    from ..server.services.signing import SigningKeyError, load_or_create
    from ..server.settings import Settings

    with user_errors():
        subject_code(subject)
        if out.exists():
            raise UsageError(f"{out} exists already; choose another --out")
        settings = Settings()
        try:
            key = load_or_create(settings.effective_signing_key_file)
        except SigningKeyError as exc:
            raise UsageError(f"cannot sign the export: {exc}") from None
        with database(settings) as sessions, transaction(sessions) as session:
            data = export_subject(session, code=subject, key=key)
        partial = out.with_name(out.name + ".partial")
        partial.write_bytes(data)
        partial.replace(out)
    stdout.print(
        f"exported subject {subject} to {out} ({len(data)} bytes), signed with key {key.key_id}",
        highlight=False,
        soft_wrap=True,
    )


def import_cmd(
    file: Annotated[Path, typer.Argument(help="A zip written by `exotune export`.")],
    as_email: Annotated[
        str | None,
        typer.Option(
            "--as",
            help="An existing user to record as the creator of sessions whose creator "
            "has no account here (and as the actor of the audit entry).",
            show_default=False,
        ),
    ] = None,
    trusted_key: Annotated[
        Path | None,
        typer.Option(
            "--trusted-key",
            help="The exporting server's public key (PEM, or base64 of its 32 bytes): the "
            "zip must be signed with it. Without it the signature is not checked.",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Create the exported subject in this database, in one transaction (all or nothing)."""
    from ..server.db.engine import transaction
    from ..server.services.archive_import import import_subject
    from ..server.services.users import get_by_email, normalize_email

    with user_errors():
        key = _public_key(trusted_key) if trusted_key is not None else None
        data = file.read_bytes()
        with database() as sessions, transaction(sessions) as session:
            user = None
            if as_email is not None:
                user = get_by_email(session, normalize_email(as_email))
                if user is None:
                    raise UsageError(f"--as {as_email}: there is no user with this email")
            result = import_subject(session, data=data, as_user=user, trusted_key=key)
    counts = ", ".join(f"{n} {name.replace('_', ' ')}" for name, n in result.counts.items())
    say = partial(stdout.print, highlight=False, soft_wrap=True)
    say(f"imported subject {result.code} (id {result.subject_id}): {counts}")
    if result.proposed_versions:
        versions = ", ".join(str(v) for v in result.proposed_versions)
        say(
            f"{len(result.proposed_versions)} threshold sets (proposed here, versions {versions}): "
            "an import approves nothing; a clinician of this database approves the set to use"
        )
    if result.sessions_ended:
        say(
            "sessions open in the export, ended here (an import binds no device): "
            + ", ".join(str(n) for n in result.sessions_ended)
        )
    say(_origin(result.signature))
    if result.unmatched_users:
        say(
            "users without an account here (kept in the audit entry): "
            + ", ".join(result.unmatched_users)
        )
    if result.unmatched_devices:
        say(
            "devices not registered here (sessions without device; serials in the audit entry): "
            + ", ".join(result.unmatched_devices)
        )


def _public_key(path: Path) -> Ed25519PublicKey:
    from ..device.state import load_public_key

    try:
        return load_public_key(path.read_bytes())
    except ValueError as exc:
        raise UsageError(f"--trusted-key {path}: {exc}") from None


def _origin(signature: SignatureCheck) -> str:
    """A line on where the zip comes from, as far as its signature shows."""
    if signature.verified:
        return f"signature verified: exported by the server with key {signature.key_id}"
    if signature.signed:
        return (
            f"signed with key {signature.key_id}, not verified (give --trusted-key with the "
            "exporter's public key to check it)"
        )
    return "not signed: its origin cannot be checked"
