"""``quick_compile_jit``: ``jax.jit`` for the fit's programs that run once or a few times per fit,
compiled for a short compile rather than a fast run.

On the CPU backend these programs are compiled with XLA:CPU's elemental fusion emitters
(``xla_cpu_use_fusion_emitters=False``) instead of the default MLIR ones: they compile in about half
the time, and a cold ``viscoimpact fit`` waits mostly for XLA's compiler. The model's evaluation of
the fit's host loop (``fitting._compile.programs.evaluate_starts``) is one of them: it runs slower,
which every warm run pays, and compiles in much less time, which a cold run waits for. The whole
multi-start solve (``fitting._compile.programs._solve``, where the loop stays compiled) through a
method that is cheap to compile keeps the default emitters. The figures are in
docs/devdocs/design-log.md. On other backends no option is passed: it names an XLA:CPU setting.
"""

from __future__ import annotations

import functools

import jax

QUICK_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def quick_compile_options() -> dict | None:
    """The compiler options of a quick-compile program on the current default backend (None: the
    defaults)."""
    return dict(QUICK_COMPILE_OPTIONS) if jax.default_backend() == "cpu" else None


class QuickCompileJit:
    """A function jitted with ``quick_compile_options()``, chosen at its first call (when the
    backend is known, not at import). ``jitted()`` is the ``jax.jit`` object itself (for
    ``jax.export``); calling it calls that, or, inside another traced program (where JAX admits
    compiler options only on the outermost jit), a plain ``jax.jit`` of the same function."""

    def __init__(self, fun, static_argnames=(), name=None):
        functools.update_wrapper(self, fun)
        # the key of its stored programs (fitting._compile.stored) and its name in JAX's logs
        if name is not None:
            self.__name__ = self.__qualname__ = name
        self._fun, self._static = fun, tuple(static_argnames)
        self._jitted = self._plain = None

    def compiler_options(self) -> dict | None:
        return quick_compile_options()

    def jitted(self):
        if self._jitted is None:
            self._jitted = jax.jit(
                self._fun, static_argnames=self._static, compiler_options=self.compiler_options()
            )
        return self._jitted

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            return self._nested(*args, **kwargs)  # inside another program, whose options apply
        return self.jitted()(*args, **kwargs)

    def _nested(self, *args, **kwargs):
        if self._plain is None:
            self._plain = jax.jit(self._fun, static_argnames=self._static)
        return self._plain(*args, **kwargs)


def quick_compile_jit(fun=None, *, static_argnames=(), name=None):
    """``jax.jit(fun, static_argnames=...)`` with the quick-compile options (module docstring);
    usable as a decorator, with or without arguments. ``name``: the wrapper's name, where it differs
    from ``fun``'s (one function compiled both ways)."""
    if fun is None:
        return functools.partial(quick_compile_jit, static_argnames=static_argnames, name=name)
    return QuickCompileJit(fun, static_argnames, name)
