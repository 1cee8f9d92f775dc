"""Password rules: what a new password must be, and when the current one must be changed.

Following NIST SP 800-63B (5.1.1.2): a minimum length and no composition rules (no "one
digit, one symbol"), but a new password is refused when it is guessable — repeated characters
or a short repeated pattern, a sequence (``abcdefghij``, ``1234567890``), a keyboard row
(``qwertyuiop``), a common password or a close variant of one, or one containing the account's
own email name. Guessability is the ``zxcvbn`` estimate (Dropbox's estimator; its bundled lists
hold the 30 000 most common passwords of real leaks plus common words and names): a password
must need at least 10^8 guesses (its score 3, "safely unguessable"). zxcvbn scores the first
:data:`SCORED_CHARACTERS` characters; a longer password is judged by them.

Expiry is off by default, as NIST recommends (forced periodic changes make people pick
weaker, predictable passwords); ``EXOTUNE_PASSWORD_MAX_AGE_DAYS`` turns it on where a site's
policy demands it. A password an administrator reset must be changed at the next login
(:func:`change_due`; authz.require_password_current enforces it).

Pure rules: no database access here (services/password_changes.py changes passwords).
"""

from __future__ import annotations

import re
import secrets
from datetime import datetime, timedelta

from zxcvbn import zxcvbn

from ..db.models import UserRow
from ..errors import InvalidInputError

MIN_PASSWORD_LENGTH = 10
MAX_PASSWORD_LENGTH = 1024
#: zxcvbn's score a new password needs: 3 = at least 10^8 guesses ("safely unguessable").
MIN_SCORE = 3
#: zxcvbn refuses longer input (its matching is slow on long strings).
SCORED_CHARACTERS = 72
#: The email name, and each of its parts, at least this long must not be in the password
#: (shorter ones, ``obs`` or ``ana``, are inside too many good passphrases to refuse).
MIN_NAME_PART = 4
ADVICE = (
    "choose a longer passphrase instead, e.g. three or four unrelated words "
    "(no digits or symbols are needed)"
)
_WORD_PARTS = re.compile(r"[^a-z0-9]+")


def _letters_and_digits(text: str) -> str:
    return _WORD_PARTS.sub("", text.lower())


def _email_names(email: str) -> list[str]:
    """The email's local part and its longer parts (``ana.lopez`` → ``analopez``, ``lopez``)."""
    local = email.partition("@")[0].lower()
    names = [_letters_and_digits(local)]
    names += [part for part in _WORD_PARTS.split(local) if len(part) >= MIN_NAME_PART]
    return [name for name in dict.fromkeys(names) if len(name) >= MIN_NAME_PART]


def _check_length(password: str) -> None:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidInputError(
            f"The password must be at least {MIN_PASSWORD_LENGTH} characters long: {ADVICE}."
        )
    if len(password) > MAX_PASSWORD_LENGTH:
        raise InvalidInputError(
            f"The password must be at most {MAX_PASSWORD_LENGTH} characters long."
        )


def _check_not_the_account(password: str, email: str) -> None:
    plain = _letters_and_digits(password)
    for name in _email_names(email):
        if name in plain:
            raise InvalidInputError(
                f"The password contains the account's email name ({name!r}), which anyone "
                f"who knows the account can guess: {ADVICE}."
            )


def _check_not_guessable(password: str, email: str) -> None:
    hints = [email, *_email_names(email), "exotune"]
    estimate = zxcvbn(password[:SCORED_CHARACTERS], user_inputs=hints)
    if int(estimate["score"]) >= MIN_SCORE:
        return
    warning = str(estimate["feedback"].get("warning") or "").strip().rstrip(".")
    why = f" ({warning[0].lower()}{warning[1:]})" if warning else ""
    raise InvalidInputError(f"This password is too easy to guess{why}: {ADVICE}.")


def check_new_password(password: str, *, email: str) -> None:
    """Refuse (422) a new password that is too short or long, names the account, or is guessable.

    ``email`` is the account's (normalized) address.
    """
    _check_length(password)
    _check_not_the_account(password, email)
    _check_not_guessable(password, email)


def password_set_at(user: UserRow) -> datetime:
    """When the user's password was last set (accounts older than the column: created)."""
    return user.password_changed_at or user.created_at


def change_due(user: UserRow, *, max_age_days: int, now: datetime) -> str | None:
    """Why the user must change their password before anything else, or None.

    ``max_age_days`` 0 means passwords never expire.
    """
    if user.must_change_password:
        return "An administrator set a temporary password for this account"
    if max_age_days and password_set_at(user) <= now - timedelta(days=max_age_days):
        return f"This account's password is older than {max_age_days} days"
    return None


def random_password(*, email: str) -> str:
    """A random password that passes these rules (a demo or temporary one, shown once)."""
    while True:  # a random one names the account or scores low almost never; draw again then
        password = secrets.token_urlsafe(12)
        try:
            check_new_password(password, email=email)
        except InvalidInputError:
            continue
        return password
