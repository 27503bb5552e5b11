"""The project's error type and its mapping to exit codes (and, for the service, HTTP statuses).

Every problem the *user* can fix (a missing file, a malformed option, a dataset whose parts do
not match) is raised as :class:`MRNetVLADError` with a one-line message that names the file or
field and what was expected. The CLI prints that line to stderr and exits with code 2. Anything
else escaping is a bug and is shown with its traceback.
"""

from __future__ import annotations

EXIT_USER_ERROR = 2


class MRNetVLADError(Exception):
    """A user-facing error: bad input, bad configuration, missing data or weights."""

    exit_code = EXIT_USER_ERROR
    status = 400  # the service's HTTP answer to a request that raised it

    def __init__(self, message: str) -> None:
        # One line, always: multi-line messages break the "one clear line" contract.
        super().__init__(" ".join(str(message).split()))

    @property
    def message(self) -> str:
        return str(self)


class UnusedSetting(MRNetVLADError):
    """A setting the run would not use (a checkpoint's vocabulary replaces it, a method ignores
    it, ...): refused, not silently dropped. ``field: why, so given is not used; leave it out``."""

    def __init__(self, field: str, why: str, given: str) -> None:
        super().__init__(f"{field}: {why}, so {given} is not used; leave it out")


class Conflict(MRNetVLADError):
    """Well-formed, but it clashes with what is there now: a name already in the map, another
    writer at work (the service answers 409)."""

    status = 409


class NotFound(MRNetVLADError):
    """It names something that is not there: an image name the map does not hold (the service
    answers 404)."""

    status = 404


class Unavailable(MRNetVLADError):
    """The files behind the request are broken or gone (a corrupt map database, a map folder
    removed while served): not the request's fault (the service answers 503)."""

    status = 503


class NotPermitted(MRNetVLADError):
    """This user may not change it: another user's files, or read-only storage (the service
    answers 403)."""

    status = 403
