"""CPD registrar
=============

The paper's registrar (BOFR-1 and BOFR-2): nonrigid Coherent Point Drift with
the pre-aligned SCAN vertices as GMM centroids and the CAD vertices as data,
behind the :class:`~bofr_core.registration.Registrar` interface. Searched:
``lam`` (smoothness strength, large = stiff) and ``beta`` (kernel width in CAD
RMS radii, large = only broad deformations); the kernel factorisation is
cached per ``beta``, and what every run shares (the E-step's CAD side and
its first E-step) is built once in :meth:`prepare`. Details:
docs/registration-cpd.md.
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from ..errors import NotPreparedError
from ..mesh import Mesh
from ..progress import CancelToken, ProgressCallback
from ..proximity import SurfaceQuery
from .base import Parameter, RegistrationOutput
from .cpd import EStepCache, KernelFactorization, Normalization, estep_cache_for, nonrigid_cpd

CPD_PARAMETERS = (
    Parameter("lam", 0.1, 1000.0, 2.0, True, "CPD smoothness strength lambda: larger is stiffer"),
    Parameter("beta", 0.3, 5.0, 2.0, True,
              "CPD kernel width beta, in CAD RMS radii: larger allows only broader deformations"),
)


class CPDRegistrar:
    """Nonrigid CPD, SCAN -> CAD, as a searchable registrar.

    Parameters
    ----------
    w : float
        Outlier weight in [0, 1).
    max_iter : int
        EM iterations at most per registration.
    tol : float
        Relative objective change to stop at.
    """

    name = "cpd"

    def __init__(self, w: float = 0.1, max_iter: int = 150, tol: float = 1e-5) -> None:
        self.w = float(w)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.parameters: tuple[Parameter, ...] = CPD_PARAMETERS
        self._kernels: dict[float, KernelFactorization] = {}
        self._scan: Optional[Mesh] = None
        self._cad_vertices: Optional[np.ndarray] = None
        self._estep_cache: Optional[EStepCache] = None

    def prepare(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery) -> None:
        """Remember the pre-aligned scan and the CAD vertices; build what every run shares.

        The E-step's CAD side and the first E-step (the same for every
        ``lam`` and ``beta``) are computed here, before the search's workers
        fork, so that they inherit them (about one dense E-step, ~40 ms for
        4,000 x 1,100 points).
        """
        self._scan = scan
        self._cad_vertices = cad.vertices
        self._norm = Normalization.from_fixed(cad.vertices)
        self._moving_normalised = self._norm.forward(scan.vertices)
        self._kernels.clear()
        self._estep_cache = estep_cache_for(scan.vertices, cad.vertices, w=self.w)

    def kernel(self, beta: float, cancel: Optional[CancelToken] = None) -> KernelFactorization:
        """The cached kernel factorisation for ``beta``."""
        if self._scan is None:
            raise NotPreparedError("CPD registrar: call prepare(scan, cad, cad_query) before kernel()")
        k = self._kernels.get(float(beta))
        if k is None:
            k = KernelFactorization.compute(self._moving_normalised, float(beta), cancel=cancel)
            self._kernels[float(beta)] = k
        return k

    def register(
        self,
        params: dict[str, float],
        *,
        progress: Optional[ProgressCallback] = None,
        cancel: Optional[CancelToken] = None,
        threads: int = 1,
        thread_budget: Optional[Callable[[], int]] = None,
    ) -> RegistrationOutput:
        """One nonrigid CPD with ``params = {"lam": ..., "beta": ...}``.

        ``threads`` share the dense E-steps; the result does not depend on it.
        ``thread_budget`` (optional, called every iteration) says how many of
        them may run now: the search raises it when its other workers are idle.
        There is no ``initial`` keyword on purpose: CPD always starts from the
        scan, and the search warm-starts only registrars that declare it.

        Raises
        ------
        NotPreparedError
            :meth:`prepare` not called.
        """
        if self._scan is None:
            raise NotPreparedError("CPD registrar: call prepare(scan, cad, cad_query) before register()")
        lam, beta = float(params["lam"]), float(params["beta"])
        res = nonrigid_cpd(
            self._scan.vertices, self._cad_vertices, lam=lam, beta=beta, w=self.w, max_iter=self.max_iter,
            tol=self.tol, kernel=self.kernel(beta, cancel), progress=progress, cancel=cancel, threads=threads,
            estep_cache=self._estep_cache, thread_budget=thread_budget,
        )
        # The run may have refined its copy of the kernel; the cache keeps the
        # base factorisation on purpose, so that every evaluation's result
        # depends only on its own (lam, beta), not on which evaluations ran
        # before it in the same worker process (serial == parallel).
        return RegistrationOutput(
            vertices=res.vertices, iterations=res.iterations, converged=res.converged, field=res.field,
            info={"sigma2": res.sigma2, "kernel_rank": res.kernel_rank, "kernel_leak": res.kernel_leak,
                  "seconds": res.seconds},
        )
