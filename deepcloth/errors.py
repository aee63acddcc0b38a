"""Typed errors of deepcloth. Library code raises these and never prints or exits; ``cli.py`` maps
each to an exit code (sysexits.h style) and one clear sentence."""

from __future__ import annotations


class DeepclothError(Exception):
    """Base class: ``str(err)`` is the one sentence the user sees."""

    exit_code = 70


class UsageError(DeepclothError):
    """The command line itself is wrong (unknown stage, bad combination of flags)."""

    exit_code = 64


class InputError(DeepclothError):
    """An input file exists but its content is unusable (corrupt, empty, NaN, not a person...)."""

    exit_code = 65


class MissingInputError(DeepclothError):
    """An input file or an upstream artefact is missing."""

    exit_code = 66


class ModelError(DeepclothError):
    """A body model or network weights cannot be loaded or do not fit."""

    exit_code = 70


class StageError(DeepclothError):
    """A stage failed for a reason inside deepcloth (a bug or a numerical failure)."""

    exit_code = 70


class StorageError(DeepclothError):
    """Reading or writing the run folder failed (disk full, permissions, locked)."""

    exit_code = 74


class ConfigError(DeepclothError):
    """The configuration has an unknown key, a wrong type or a bad value."""

    exit_code = 78


EXIT_CODES = {
    0: "success",
    64: "usage error (bad command line)",
    65: "bad input data (corrupt, empty, non-finite, not a person)",
    66: "missing input (file or upstream artefact not found)",
    70: "internal error (a bug, or a model/stage failure)",
    74: "I/O error (cannot read or write the run folder, or it is locked)",
    78: "configuration error (unknown key, wrong type, bad value)",
}
