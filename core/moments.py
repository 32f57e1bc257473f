"""The one contract shared by every uncertainty-propagating block.

A *block* maps a Gaussian input ``x ~ N(m, s)`` of dimension ``D`` to the moments of its
output ``y`` of dimension ``E`` (exactly, or by moment matching where the output is not
Gaussian):

* ``M`` -- the output mean, of shape (E,);
* ``S`` -- the output covariance, of shape (E, E), symmetric positive semi-definite;
* ``C`` -- the input-output covariance premultiplied by the inverse input covariance,
  ``C = s^{-1} cov[x, y]``, of shape (D, E) (the MATLAB PILCO convention,
  docs/maths.md §blocks), so that the joint covariance of ``[x; y]`` is
  ``[[s, s C], [(s C)^T, S]]``.

Derivatives are computed only when asked for (``grad=True``) and returned in a
:class:`Derivatives` container attached to the :class:`Moments`.

Convention for derivatives with respect to a covariance matrix
---------------------------------------------------------------
This is the single place the convention is stated; every block follows it. A covariance
``s`` is always symmetric, so only symmetric perturbations ``ds`` are meaningful. The
derivative ``dFds`` of a quantity ``F`` with respect to ``s`` is the *symmetric* array ``G``
(``G[..., i, j] == G[..., j, i]``) such that, for every symmetric perturbation ``ds``::

    dF = sum_ij G[..., i, j] * ds[i, j]

Equivalently ``G[..., i, j]`` is the derivative of ``F`` along the symmetric direction
``(E_ij + E_ji) / 2`` (``E_ii`` on the diagonal). The finite-difference tests perturb ``s``
exactly along these directions. Chaining with another symmetric derivative is then a plain
contraction over both indices (see :mod:`core.chain`).

Parameter derivatives
---------------------
A block with parameters (the policy) exposes them as one flat vector ``p`` of length ``P``
(``block.params``) and returns ``dMdp`` (E, P), ``dSdp`` (E, E, P), ``dCdp`` (D, E, P); a
block without parameters leaves them ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Block", "Derivatives", "Moments", "symmetrize"]


def symmetrize(G: np.ndarray) -> np.ndarray:
    """Return ``(G + G^T) / 2`` over the last two axes.

    Parameters
    ----------
    G : ndarray of shape (..., D, D)

    Returns
    -------
    ndarray of shape (..., D, D)
    """
    return 0.5 * (G + np.swapaxes(G, -1, -2))


@dataclass(frozen=True, slots=True)
class Derivatives:
    """Derivatives of a block's moments with respect to its input moments and parameters.

    Attributes
    ----------
    dMdm : ndarray of shape (E, D)
    dMds : ndarray of shape (E, D, D)
    dSdm : ndarray of shape (E, E, D)
    dSds : ndarray of shape (E, E, D, D)
    dCdm : ndarray of shape (D, E, D)
    dCds : ndarray of shape (D, E, D, D)
    dMdp : ndarray of shape (E, P) or None
    dSdp : ndarray of shape (E, E, P) or None
    dCdp : ndarray of shape (D, E, P) or None

    Derivatives with respect to ``s`` follow the symmetric convention of this module.
    """

    dMdm: np.ndarray
    dMds: np.ndarray
    dSdm: np.ndarray
    dSds: np.ndarray
    dCdm: np.ndarray
    dCds: np.ndarray
    dMdp: np.ndarray | None = None
    dSdp: np.ndarray | None = None
    dCdp: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class Moments:
    """Output moments of a block at a Gaussian input.

    Attributes
    ----------
    M : ndarray of shape (E,)
        Output mean.
    S : ndarray of shape (E, E)
        Output covariance.
    C : ndarray of shape (D, E)
        ``s^{-1} cov[x, y]``: input-output covariance premultiplied by the inverse input
        covariance.
    d : Derivatives or None
        Present only when the block was called with ``grad=True``.
    """

    M: np.ndarray
    S: np.ndarray
    C: np.ndarray
    d: Derivatives | None = None


@runtime_checkable
class Block(Protocol):
    """An uncertainty-propagating block.

    ``block(m, s, grad=False)`` takes an input mean ``m`` of shape (D,) and covariance ``s``
    of shape (D, D) and returns :class:`Moments`; with ``grad=True`` it also fills
    ``Moments.d``. ``n_params`` is the length of the block's flat parameter vector (0 for a
    block without parameters).
    """

    n_params: int

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments: ...
