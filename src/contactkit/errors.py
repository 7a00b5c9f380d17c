"""Exceptions shared by every part of contactkit."""


class ContactkitError(Exception):
    """Base class. ``str(err)`` is a one-line message a person can act on."""


class EpisodeError(ContactkitError):
    """Bad input for one episode: the runner quarantines it and goes on.

    Raise it with a one-line reason naming the file or stream, e.g.
    ``EpisodeError("log.mcap: /ft/wrench has non-finite values at t=1.234 s")``.

    Bad input stays bad: a re-run keeps the unit quarantined without running
    it again while its key (stage version, config, inputs) is unchanged. Pass
    ``retry=True`` for a failure that may not repeat (a timeout, a killed
    worker): such a unit is tried again on every run, as is one raised
    ``from`` an OSError or MemoryError (a read error on a worker, a full disk).
    """

    def __init__(self, *args, retry: bool = False):
        super().__init__(*args)
        self.retry = retry


class SchemaError(ContactkitError):
    """A sample, config or file does not match its declared schema."""


class MissingExtraError(ContactkitError, ImportError):
    """An optional dependency is missing; the message names the extra."""


def require(module: str, extra: str):
    """Import ``module`` or raise a MissingExtraError naming the pip extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise MissingExtraError(
            f"{module} is not installed: pip install 'contactkit[{extra}]'"
        ) from exc
