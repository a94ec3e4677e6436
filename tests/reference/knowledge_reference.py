"""The knowledge map's step (thesis 3.7, eq. 3.12-3.15) written the obvious way: float64, the
full grid, ``scipy.ndimage.gaussian_filter``; ``agent.knowledge.advance`` agrees with it to
``KNOWLEDGE_RTOL`` of the map's maximum."""

import numpy as np
from scipy import ndimage

from agent.knowledge import KnowledgeMap

TRUNCATE = 4.0  # the blur kernel's radius in standard deviations (scipy's default)


def advance_naive(kmap: KnowledgeMap, footprints, cfg, step: int) -> KnowledgeMap:
    """The map at ``step`` (after ``kmap.step``): ``step - kmap.step`` fades and blurs (none for
    a new map), then ``1 / Var`` of each footprint, in ``(step, sender)`` order, inside its
    rectangle. Inputs are ``advance``'s valid ones (its refusals are tested on it alone)."""
    n = 0 if kmap.step < 0 else int(step) - kmap.step
    fps = sorted(footprints, key=lambda f: f.order_key)
    grid = kmap.grid
    k = np.array(kmap.values, dtype=np.float64)
    sigma_cells = (cfg.blur_sigma_m / grid.dy_m, cfg.blur_sigma_m / grid.dx_m)  # (rows=y, cols=x)
    for _ in range(n):
        if cfg.blur_sigma_m > 0:
            # K_blur = G * K (3.14)
            k = ndimage.gaussian_filter(k, sigma=sigma_cells, mode="reflect", truncate=TRUNCATE)
        k = cfg.alpha_fading * k
    x, y = grid.mesh()
    for fp in fps:
        cx, cy = (float(c) for c in fp.center_m)
        hx, hy = (float(h) for h in fp.half_width_m)
        s2, l2 = float(fp.sigma_disc_m) ** 2, float(fp.sigma_lens) ** 2
        inside = (np.abs(x - cx) <= hx) & (np.abs(y - cy) <= hy)
        # Var = sigma_disc^2 + sigma_lens^2 |r - r_c|^2 (3.12)
        var = s2 + l2 * ((x - cx) ** 2 + (y - cy) ** 2)
        # K += 1 / Var inside the footprint (3.13, 3.15)
        k = k + np.where(inside, 1.0 / var, 0.0)
    return KnowledgeMap(region=kmap.region, grid=grid, values=k, step=int(step))
