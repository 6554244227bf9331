"""The paper's hard case: 200 noisy points on a 1.5 x 2.0 mm patch of an eye-sized ellipsoid.

Accuracy is measured along the camera axis (robot z): the RMS over an (x, y) grid of the
lower-sheet height difference between the fitted and the true ellipsoid, over the patch and
over a 3 x 3 mm neighbourhood.  The trial seeds (0..29, 100..129) are not those the default
regularisation gain was tuned on (1000.., 2000.., 3000..).
"""

from __future__ import annotations

import numpy as np

from retnav.bench.geometry import paper_case, surface_errors, surface_rms
from retnav.errors import GeometryError
from retnav.geometry import fit_ellipsoid

N_TRIALS = 30


def _errors(case, **kw) -> tuple[float, float, float]:
    """(patch RMS um, neighbourhood RMS um, centre error mm); inf where the fit is unusable
    (no fit, or the fitted ellipsoid does not cover the region)."""
    try:
        fit = fit_ellipsoid(case.points, case.weights, **kw)
    except GeometryError:
        return np.inf, np.inf, np.inf
    out = []
    for size in (case.patch_size, np.array([3.0, 3.0])):
        try:
            out.append(1e3 * surface_rms(fit, case, size))
        except GeometryError:
            out.append(np.inf)
    return out[0], out[1], float(np.linalg.norm(fit.center - case.truth.center))


def _trials(kw_fn) -> np.ndarray:
    """Errors (N_TRIALS, 3) of the fit with keywords ``kw_fn(prior)`` over the trials."""
    out = []
    for seed in range(N_TRIALS):
        case = paper_case(np.random.default_rng(seed), sigma=0.03)
        prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
        out.append(_errors(case, **kw_fn(prior)))
    return np.array(out)


def test_regularised_fit_meets_accuracy_goals() -> None:
    res = _trials(lambda prior: prior)  # default method and default lam with the prior
    patch, nbhd = res[:, 0], res[:, 1]
    print(
        f"\nregularised (default): patch median {np.median(patch):.2f} um, worst "
        f"{patch.max():.2f} um; 3x3 mm median {np.median(nbhd):.2f} um, worst "
        f"{nbhd.max():.2f} um"
    )
    assert np.median(patch) <= 5.0
    assert patch.max() <= 10.0
    assert np.median(nbhd) <= 12.0
    assert nbhd.max() <= 25.0


def test_unregularised_versus_regularised_side_by_side() -> None:
    reg = _trials(lambda prior: prior)
    unreg = _trials(lambda prior: {})
    alg_reg = _trials(lambda prior: dict(prior, method="algebraic"))
    alg_unreg = _trials(lambda prior: {"method": "algebraic"})
    rows = [
        ("geometric, prior (default)", reg),
        ("geometric, no prior", unreg),
        ("algebraic (paper), prior", alg_reg),
        ("algebraic (paper), no prior", alg_unreg),
    ]
    print("\nfit                          patch med/max um   3x3 med/max um   centre err med mm")
    for name, r in rows:
        print(
            f"{name:28s} {np.median(r[:, 0]):7.2f} {r[:, 0].max():7.2f}   "
            f"{np.median(r[:, 1]):7.2f} {r[:, 1].max():7.2f}   {np.median(r[:, 2]):7.2f}"
        )
    # Without the prior the problem is badly conditioned: centres are off by millimetres and
    # the surface extrapolates poorly beyond the patch.
    assert np.median(unreg[:, 2]) > 3.0
    assert np.median(alg_unreg[:, 2]) > 3.0
    assert np.median(reg[:, 2]) < 1.0
    assert np.median(unreg[:, 1]) > 2.0 * np.median(reg[:, 1])
    assert np.mean(reg[:, 1] < unreg[:, 1]) >= 0.8
    # The regulariser helps the paper's algebraic fit just as much; the refined fit is still
    # more accurate over the neighbourhood, which is why it is the default.
    assert np.median(alg_unreg[:, 0]) > 5.0 * np.median(alg_reg[:, 0])
    assert np.median(reg[:, 1]) < np.median(alg_reg[:, 1])


def test_weights_from_sigma_improve_the_fit() -> None:
    # Points with sigma uniform in 0.02..0.05 mm: 1/sigma^2 weights beat equal weights of the
    # same mean precision (the prior keeps the same relative strength).
    win, err_w, err_u = [], [], []
    for seed in range(100, 100 + N_TRIALS):
        case = paper_case(np.random.default_rng(seed), sigma=(0.02, 0.05))
        prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
        fw = fit_ellipsoid(case.points, case.weights, **prior)
        fu = fit_ellipsoid(
            case.points, np.full(len(case.points), 1 / np.mean(case.sigma**2)), **prior
        )
        ew, eu = surface_errors(fw, case)[0], surface_errors(fu, case)[0]
        err_w.append(ew)
        err_u.append(eu)
        win.append(ew < eu)
    assert np.mean(err_w) < np.mean(err_u)
    assert np.mean(win) > 0.5


def test_accuracy_goals_hold_in_every_batch_of_30() -> None:
    # The goals are not a property of one lucky set of seeds: ten further batches of 30
    # trials (seeds 200..499) each meet them.
    res = np.array([_trials_from(200 + 30 * b) for b in range(10)])  # (10, 30, 3)
    med_patch, worst_patch = np.median(res[..., 0], axis=1), res[..., 0].max(axis=1)
    med_nbhd, worst_nbhd = np.median(res[..., 1], axis=1), res[..., 1].max(axis=1)
    print(
        f"\n10 batches: patch median {med_patch.min():.2f}-{med_patch.max():.2f} um, worst "
        f"{worst_patch.min():.2f}-{worst_patch.max():.2f} um; 3x3 mm median "
        f"{med_nbhd.min():.2f}-{med_nbhd.max():.2f} um, worst {worst_nbhd.min():.2f}-"
        f"{worst_nbhd.max():.2f} um"
    )
    assert np.all(med_patch <= 5.0) and np.all(worst_patch <= 10.0)
    assert np.all(med_nbhd <= 12.0) and np.all(worst_nbhd <= 25.0)


def _trials_from(first_seed: int) -> np.ndarray:
    out = []
    for seed in range(first_seed, first_seed + N_TRIALS):
        case = paper_case(np.random.default_rng(seed), sigma=0.03)
        out.append(_errors(case, prior_center=case.prior_center, prior_radius=case.prior_radius))
    return np.array(out)
