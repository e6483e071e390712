"""The errors torchrl_core raises on purpose: one base class, :class:`TorchRLCoreError`.

Each subclass is also the builtin exception it refines (a :class:`InputError` is a
``ValueError``), so ``except ValueError`` and ``pytest.raises(ValueError)`` keep working, while
``except TorchRLCoreError`` catches exactly what the library reports as bad input or a failed
run, and never a bug's ``ValueError`` from elsewhere. The command line reports these (and the
operating system's ``OSError``) on one line; anything else keeps its traceback.

Examples:
    >>> from torchrl_core.errors import InputError, TorchRLCoreError
    >>> try:
    ...     raise InputError("epochs must be an integer >= 1, got 0.")
    ... except ValueError as err:
    ...     isinstance(err, TorchRLCoreError)
    True
"""

from __future__ import annotations

__all__ = [
    "InputError",
    "InputFileNotFoundError",
    "InputTypeError",
    "MissingDependencyError",
    "NonFiniteError",
    "OutputExistsError",
    "RunError",
    "TorchRLCoreError",
    "UnknownKeyError",
]


class TorchRLCoreError(Exception):
    """Base of every error torchrl_core raises on purpose, with a message that names the
    argument, file or key and what is accepted.

    Examples:
        >>> issubclass(InputError, TorchRLCoreError) and issubclass(InputError, ValueError)
        True
    """


class InputError(TorchRLCoreError, ValueError):
    """A value the library cannot accept: out of range, unknown name, inconsistent settings.

    Examples:
        >>> str(InputError("lr must be a finite number > 0, got nan."))
        'lr must be a finite number > 0, got nan.'
    """


class InputTypeError(TorchRLCoreError, TypeError):
    """An argument of the wrong type.

    Examples:
        >>> issubclass(InputTypeError, TypeError)
        True
    """


class UnknownKeyError(TorchRLCoreError, KeyError):
    """A key (a task, a TensorDict entry, a config field) that is not there. Its ``str`` is the
    message, without the quotes ``KeyError`` adds.

    Examples:
        >>> str(UnknownKeyError("no prototype for task 'reach-v3'"))
        "no prototype for task 'reach-v3'"
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class OutputExistsError(TorchRLCoreError, FileExistsError):
    """An output that exists and would be replaced (pass ``overwrite=True`` / ``--overwrite``).

    Examples:
        >>> issubclass(OutputExistsError, FileExistsError)
        True
    """


class InputFileNotFoundError(TorchRLCoreError, FileNotFoundError):
    """An input file or folder that is not there.

    Examples:
        >>> issubclass(InputFileNotFoundError, OSError)
        True
    """


class RunError(TorchRLCoreError, RuntimeError):
    """A run that cannot go on: a device that is not there, a worker that died, a resume that
    does not match.

    Examples:
        >>> issubclass(RunError, RuntimeError)
        True
    """


class NonFiniteError(TorchRLCoreError, FloatingPointError):
    """A non-finite loss or input that stopped a training run.

    Examples:
        >>> issubclass(NonFiniteError, ArithmeticError)
        True
    """


class MissingDependencyError(TorchRLCoreError, ImportError):
    """An optional dependency that is not installed; the message says what to install.

    Examples:
        >>> issubclass(MissingDependencyError, ImportError)
        True
    """
