"""Configuration of the hierarchical RGB template-matching flow (:class:`FlowConfig`)."""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx

STRATEGIES = ("gauss_newton", "descent", "particles")


class FlowConfig(eqx.Module):
    """Static settings of :func:`jvslam.flow.hierarchical_flow` and :func:`flow_at_points`.

    All fields are Python scalars/tuples, so ``eqx.filter_jit`` treats them as static: changing
    one recompiles. Pixel quantities are in pixels of the pyramid level being matched unless
    stated otherwise; angles in radians.

    Attributes:
        window: (width, height) of one template in pixels of the level it is matched at. The
            finest windows of a 640x480 frame are 20x15 px, i.e. 32x32 windows.
        n_levels: number of window levels (1, 2, 4, ..., 2**(n_levels-1) windows per side);
            window level k is matched on pyramid level ``n_levels - 1 - k``, so every template
            has ``window[0] * window[1]`` (~300) pixels.
        strategy: ``"gauss_newton"`` (Levenberg-Marquardt on the autodiff Jacobian, default,
            the most accurate), ``"descent"`` (the original finite-difference gradient descent)
            or ``"particles"`` (random hypotheses with shrinking spread).
        gn_iters: Levenberg-Marquardt iterations per window at each window level, coarsest
            first (length ``n_levels``; the last value is reused if shorter). Default
            ``(6, 6, 5, 4, 2, 1)``: with the neighbour candidates, 2 instead of 3 at the
            second-finest level gives the same EPE on the benchmark and 6 held-out simulator
            pairs (within 0.006 px) for ~1-3 ms less per 640x480 pair; 1 there is better on
            the simulator (pooled 0.118 vs 0.122 px) but worse on Middlebury (0.34 vs 0.28).
        gn_variant: ``"inverse_compositional"`` (default: the Jacobian comes from the template
            once per window, each iteration only samples frame 1; ~2-3x cheaper) or
            ``"forward_additive"`` (Jacobian of frame 1 at the current warp each iteration).
        jacobian: forward-additive only: ``"analytic"`` (fused, from the interpolant) or
            ``"jacfwd"`` (``jax.jacfwd`` of the residual vector; same numbers, slower).
        gn_final_step: apply the last LM step (if < 0.5 px) without evaluating it.
        gn_lambda0: initial Marquardt damping (relative to diag(J^T J)).
        gn_tol: convergence threshold on the LM step (px, with rotation scaled by
            ``rot_radius``).
        gn_fail_step: LM: ``FlowResult.not_converged`` (and the point tracker's
            ``NOT_CONVERGED``) when the last proposed step (evaluated or not) is longer than
            this (px). 1/4 px: on the benchmark pairs 0-32 % of windows, with mean EPE
            0.05-0.18 px for the others vs 0.3-4 px for the flagged ones, but as a predictor
            of EPE > 1 px only ROC AUC 0.6 (``experiments/flow_failed_flag.py``).
        fail_quality: ``FlowResult.failed`` = not determinable or ``combined_quality <
            fail_quality`` (full frame; ``quality < fail_quality`` for
            :func:`flow_at_points`). Chosen on the benchmark pairs for the flag's ROC AUC
            for EPE > 1 px and checked on held-out pairs (docs/flow.md, "The `failed`
            flag").
        max_steps: descent: steps before giving up (then ``failed``).
        stop_step: descent: stop when the step length falls below this (px).
        step0: descent: initial step length (px).
        fd_step_t: descent: finite-difference step for translation (px).
        fd_step_alpha: descent: finite-difference step for rotation (rad).
        worse_factor: descent: random restart from the best hypothesis when the SSD exceeds
            ``worse_factor`` times the starting SSD.
        restart_radius: descent: uniform spread of a random restart (px).
        n_particles: particles per round; ``n_rounds`` rounds (~200 hypotheses in all).
        n_rounds: particle rounds; the spread shrinks by ``particle_shrink`` each round.
        particle_spread: (px, px, rad) standard deviation of the first round.
        particle_shrink: factor applied to the spread after each round.
        out_penalty_factor: a pixel whose warped position leaves frame 1 adds
            ``out_penalty_factor * 2 * sum_c var_c(template)`` to the SSD (the mean squared
            difference of two unrelated pixels of this template), so a patch cannot win by
            leaving the image.
        out_penalty_floor: lower bound of that per-pixel penalty ([0,1]^2 intensity units).
        sigma_floor: lower bound of the per-residual noise std used for the covariance.
        quality_scale: flow std (px, level 0) at which ``quality`` is 0.5.
        min_valid_fraction: a match with fewer valid pixels is not determinable.
        min_grad: smallest RMS image gradient (intensity per px) for a determinable match.
        rot_radius: px per rad used to compare rotation with translation (descent steps, LM
            convergence test); default ``fd_step_t / fd_step_alpha`` (~14.3 px, a typical
            template radius).
        point_levels: :func:`flow_at_points` runs a short coarse-to-fine on the same centre
            over pyramid levels ``point_levels - 1 ... 0`` (templates of ``window`` px at each
            level, so coarser levels see more context and a larger capture range). Default 3:
            recovers ~10 px prediction errors (zero-initialised 640x480 simulator pairs:
            EPE 0.35 px vs 5 px with 2 levels), ~0.5 ms more for 64 points than 2 levels.
        point_gn_iters: LM iterations per level in :func:`flow_at_points`, coarsest first
            (the per-window path, ``point_slices=False``).
        point_slices: :func:`flow_at_points` (always when it is given ``search_cov``) reads
            templates and samples as one block slice
            per point with shared bilinear weights (gathers only near the border), runs
            ``point_track_iters`` plain inverse-compositional Gauss-Newton steps per level and
            one rotated round at the finest level (:func:`jvslam.flow._points.point_flow`);
            lower EPE than the per-window matcher of the hierarchy (``False``; always used for
            other strategies, ``gn_variant="forward_additive"``, ``zncc`` and
            ``lock_correction``) on the benchmark pair; at one level (``search_cov`` with small
            ellipses) ~1.2-1.7x faster than the per-window default at 3 levels, at all 3
            levels ~2x slower (its coarse-level templates; docs/flow.md).
        point_capture_px: :func:`track_point_templates`: capture radius (level-0 px) of the
            finest level; pyramid level ``l >= 1`` is used for a point only when its n-sigma
            search radius exceeds ``point_capture_px * 2**(l - 1)``.
        point_track_iters: :func:`track_point_templates` (and :func:`flow_at_points` with
            ``point_slices``): at most this many LM iterations at
            pyramid level 0, 1, 2, ... (**finest first**; the last value is reused); the loop
            stops as soon as every point has converged.
        point_rectify_deg: :func:`track_point_templates`: the current frame is resampled
            rotated (bilinear, 4 gathers per pixel) around a point only when its rotation
            estimate exceeds this (deg); below it the rotation is estimated to first order
            while the shift is searched by slicing a pixel-aligned patch (no per-pixel
            gathers).
        point_rounds: :func:`track_point_templates`: at most this many resampling rounds per
            level (a point that reached the patch margin, or rotated further, is resampled
            around its new estimate).
        point_rot_iters: :func:`flow_at_points` (block-slice path): Gauss-Newton steps of the
            rotated round at the finest level (1 step: EPE mean 0.058 instead of 0.051 px on
            the ``bench_points`` pair, ~20 % less time).
        point_colour: :func:`flow_at_points` (block-slice path): ``"rgb"`` matches the three
            channels; ``"project"`` projects each point's frame-0 template and its frame-1
            samples on one unit colour direction per point (the principal direction of the
            template's colour gradients, the top eigenvector of ``sum_pixels gx gx^T + gy gy^T``
            over RGB: the projection keeping the most gradient energy, so low-contrast green /
            brown texture keeps its colour contrast) and matches that single channel (a third
            of the per-pixel work; docs/flow.md, session 13); ``"grey"`` the same on the fixed
            direction ``(1, 1, 1) / sqrt(3)`` (no colour analysis; blind to isoluminant edges).
        point_min_quality: :func:`track_point_templates`: a match with a lower ``quality``
            is ``LOST`` (0.2: a standard deviation of ~1 px along the weakest direction).
        neighbour_levels: on the finest ``neighbour_levels`` window levels each window
            starts from the best of four predictions, its own parent's and those of the three
            other parents nearest to it, by the SSD on a subsampled template (a parent that
            went wrong, e.g. over featureless sky, no longer drags all its children with it).
            0 = own parent only (the original hierarchy). Default 2: on the benchmark pairs
            Middlebury 0.513 -> 0.275 px mean EPE and the procedural low-contrast pair 0.245
            -> 0.053 px, others within +-0.003 px, for 2-4 % more time
            (``experiments/flow_neighbours.py``).
        neighbour_stride: the candidates' SSD uses every ``neighbour_stride``-th template
            pixel in x and y (3: 35 of the 300 px; 2 and 4 gave the same EPE).
        neighbour_margin: another parent's prediction is taken only if its SSD is below
            ``neighbour_margin`` times the own parent's (1.0 = plain minimum, which cost the
            noisy simulator pair 0.077 -> 0.092 px).
        zncc: also compute the ZNCC at the optimum of the last level (``FlowResult.zncc``;
            0 otherwise). Off by default: as a predictor of large errors it is no better than
            chance (pooled ROC AUC for EPE > 1 px 0.54, against 0.87 for ``quality`` and 0.94
            for ``combined_quality``, ``experiments/bench_flow.py``) and its four moment
            passes over the finest templates cost 17-19 % of the full-frame time (same-process
            A/B, 2026-12-15: 29.1 -> 23.7 and 33.9 -> 28.2 ms median; the flow is identical).
        lock_correction: subtract the bias of bilinear sampling from the finest level's
            translation (inverse-compositional LM only; :func:`~._template.
            interpolation_bias`: the optimum of a match on a linearly interpolated frame 1 is
            pulled towards half pixels by up to ~0.016 w^2 px for image frequency w rad/px).
            Measured (``experiments/flow_precision.py``, docs/flow.md "Sub-pixel
            precision", 17 aerial pairs): bias amplitude 0.016 -> 0.003 px, median EPE
            0.045 -> 0.041 px (held-out simulator pairs 1.01x -> 0.89x PyrLK's), mean
            0.067 -> 0.064; off by default because it costs 2.7x the full-frame time
            (whole-image finite differences on XLA:CPU).
        fine_window: template (width, height) on the finest window level (and the last
            level of :func:`flow_at_points`); None = ``window``. Templates larger than the
            window tile overlap their neighbours: more pixels per match lower the
            noise-limited error on low-contrast footage, at the price of time and of
            blurrier motion boundaries. Measured (``experiments/flow_template_size.py``,
            bench + held-out pairs): ``(26, 19)`` takes the low-contrast kinds' mean EPE
            10-15 % lower (sim-lowc 0.069 -> 0.062, gopro-warp-lowc 0.133 -> 0.119 px) for
            ~1.8x the full-frame time, and Middlebury 0.275 -> 0.311 px. Keep ``width`` even and
            ``height`` odd on 640x480 (templates then sit on pixel centres: read, not
            interpolated).
    """

    window: tuple[int, int] = (20, 15)
    n_levels: int = 6
    strategy: str = "gauss_newton"
    gn_iters: tuple[int, ...] = (6, 6, 5, 4, 2, 1)
    gn_final_step: bool = True
    gn_variant: str = "inverse_compositional"
    jacobian: str = "analytic"
    gn_lambda0: float = 1e-3
    gn_tol: float = 1e-3
    gn_fail_step: float = 0.25
    fail_quality: float = 0.8
    max_steps: int = 50
    stop_step: float = 1.0 / 8.0
    step0: float = 0.5
    fd_step_t: float = 1.0 / 32.0
    fd_step_alpha: float = math.radians(1.0 / 8.0)
    worse_factor: float = 1.5
    restart_radius: float = 1.0
    n_particles: int = 50
    n_rounds: int = 4
    particle_spread: tuple[float, float, float] = (1.0, 1.0, math.radians(1.0))
    particle_shrink: float = 0.4
    out_penalty_factor: float = 1.0
    out_penalty_floor: float = 1e-4
    sigma_floor: float = 1.0 / 255.0
    quality_scale: float = 0.25
    min_valid_fraction: float = 0.25
    min_grad: float = 1e-3
    point_levels: int = 3
    point_gn_iters: tuple[int, ...] = (3, 2, 1)
    point_slices: bool = False
    point_capture_px: float = 2.0
    point_track_iters: tuple[int, ...] = (3, 2, 2)
    point_min_quality: float = 0.2
    point_rectify_deg: float = 1.0
    point_rounds: int = 2
    point_rot_iters: int = 2
    point_colour: str = "rgb"
    neighbour_levels: int = 2
    neighbour_stride: int = 3
    neighbour_margin: float = 0.75
    zncc: bool = False
    lock_correction: bool = False
    fine_window: tuple[int, int] | None = None

    def __check_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if self.gn_variant not in ("inverse_compositional", "forward_additive"):
            raise ValueError(f"unknown gn_variant {self.gn_variant!r}")
        if self.jacobian not in ("analytic", "jacfwd"):
            raise ValueError(f"jacobian must be 'analytic' or 'jacfwd', got {self.jacobian!r}")
        if self.n_levels < 1:
            raise ValueError("n_levels must be >= 1")
        if self.window[0] < 2 or self.window[1] < 2:
            raise ValueError("window must be at least 2x2 px")
        if self.point_levels < 1:
            raise ValueError("point_levels must be >= 1")
        if self.neighbour_levels < 0 or self.neighbour_stride < 1:
            raise ValueError("neighbour_levels must be >= 0 and neighbour_stride >= 1")
        if self.neighbour_stride > min(self.window):
            raise ValueError(f"neighbour_stride must be <= min(window) = {min(self.window)}")
        if self.fine_window is not None:
            if len(self.fine_window) != 2 or min(self.fine_window) < 2:
                raise ValueError(f"fine_window must be (w, h) >= 2, got {self.fine_window}")
            if self.neighbour_stride > min(self.fine_window):
                raise ValueError("neighbour_stride must be <= min(fine_window)")
        if self.point_colour not in ("rgb", "project", "grey"):
            raise ValueError(
                f"point_colour must be 'rgb', 'project' or 'grey', got {self.point_colour!r}"
            )
        if not 0.0 < self.neighbour_margin <= 1.0:
            raise ValueError(f"neighbour_margin must be in (0, 1], got {self.neighbour_margin}")

    @classmethod
    def fast_points(cls, **overrides) -> FlowConfig:  # noqa: ANN003
        """Settings for :func:`flow_at_points` with ``search_cov`` at PyrLK's speed or below:
        one projected colour channel per point (``point_colour="project"``) and no rotated
        round (``point_rounds=1``: the rotation estimated to first order only). Idle 2-core
        machine, the ``bench_points`` pair (session 15, ``experiments/points_ab.py``): 64
        points 0.79-0.97x PyrLK's time in two runs (the RGB default 1.6x), 16 / 128 / 256 points
        0.62-0.69 / 0.93-1.03 / 1.02-1.04x; median EPE 0.049 px against PyrLK's 0.085 (RGB
        0.044), mean 0.073 vs 0.113 (RGB 0.051), below PyrLK's on the low-contrast and the
        Middlebury pairs too. The rotation is estimated to first order only (analytic 2-deg
        pair: shifts within 0.1 px, the default's rotated round 0.05 px)."""
        return cls(**({"point_colour": "project", "point_rounds": 1} | overrides))

    def finest(self) -> FlowConfig:
        """The settings of the finest window level (``window`` = ``fine_window`` if set)."""
        if self.fine_window is None or tuple(self.fine_window) == tuple(self.window):
            return self
        return dataclasses.replace(self, window=tuple(self.fine_window), fine_window=None)

    @property
    def rot_radius(self) -> float:
        """px per rad used to make rotation commensurate with translation."""
        return self.fd_step_t / self.fd_step_alpha

    def iters_at(self, k: int) -> int:
        """LM iterations at window level ``k`` (0 = coarsest)."""
        return int(self.gn_iters[min(k, len(self.gn_iters) - 1)])

    def point_track_iters_at(self, level: int) -> int:
        """LM iterations of :func:`track_point_templates` at pyramid ``level`` (0 = finest)."""
        return int(self.point_track_iters[min(level, len(self.point_track_iters) - 1)])

    def point_iters_at(self, i: int) -> int:
        """LM iterations at the ``i``-th (coarsest first) level of :func:`flow_at_points`."""
        return int(self.point_gn_iters[min(i, len(self.point_gn_iters) - 1)])
