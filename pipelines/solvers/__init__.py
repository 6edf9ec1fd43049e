"""Solver backends for the controller's QP, behind one front.

One module per backend; each exposes ``NAME``, ``SUPPORTS_SOC`` and a ``Session`` class
built from a :class:`~hhcctl.pipelines.solvers.base.QPProblem` whose
``.solve(q, h, b, bh=None) -> Solution`` solves it for new vectors (the matrices stay
fixed, so a controller that steps with a fixed T reuses the factorised setup where the
backend can; ``bh``, when given, is ``[b; h]`` stacked, for backends that take them so).

The registry fills itself from the imports that succeed: ``clarabel`` (through Clarabel's
own API, so the cone form is available), ``daqp`` (DAQP's own API), ``interior-point``
(the built-in dense Mehrotra predictor-corrector, always there) and every solver
qpsolvers finds installed, under ``qpsolvers:<name>``. Backend modules are imported only
when a backend is asked for, so importing this package costs nothing.
"""

from __future__ import annotations

import importlib
import importlib.util

from hhcctl.errors import InputError

__all__ = ["available", "get_backend", "solve_qp"]

#: name -> module; qpsolvers' solvers are added by :func:`available`.
_NATIVE = {
    "clarabel": ("hhcctl.pipelines.solvers.clarabel_", "clarabel"),
    "daqp": ("hhcctl.pipelines.solvers.daqp_", "daqp"),
    "interior-point": ("hhcctl.pipelines.solvers.interior_point", None),
}


def _qpsolvers_names() -> list[str]:
    if importlib.util.find_spec("qpsolvers") is None:
        return []
    try:
        import qpsolvers
    except Exception:  # a broken install is simply not a backend
        return []
    return sorted(qpsolvers.available_solvers)


def available() -> list[str]:
    """Names of the installed backends (those whose imports succeed)."""
    names = [n for n, (_, dep) in _NATIVE.items()
             if dep is None or importlib.util.find_spec(dep) is not None]
    return names + [f"qpsolvers:{s}" for s in _qpsolvers_names()]


def get_backend(name: str):
    """Return the backend module for ``name``.

    ``"qpsolvers:<solver>"`` selects any solver qpsolvers has installed; a bare name that
    is not native but is a qpsolvers solver is accepted too.

    Raises
    ------
    InputError
        The backend is not installed; the message lists the installed ones.
    """
    if name in _NATIVE:
        module, dep = _NATIVE[name]
        if dep is None or importlib.util.find_spec(dep) is not None:
            return importlib.import_module(module)
    else:
        sub = name.split(":", 1)[1] if name.startswith("qpsolvers:") else name
        if sub in _qpsolvers_names():
            mod = importlib.import_module("hhcctl.pipelines.solvers.qpsolvers_")
            return mod.for_solver(sub)
    raise InputError(f"solver {name!r} is not installed; installed: {', '.join(available())}")


def solve_qp(problem, solver: str = "clarabel", options: dict | None = None):
    """Solve one :class:`QPProblem` with the named backend (no verification)."""
    backend = get_backend(solver)
    return backend.Session(problem, options).solve(problem.q, problem.h, problem.b)
