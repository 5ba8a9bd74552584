"""The options of the learned refiner (:class:`RefineParams`): the policy steps, the scoring, the ICP polish, the ICP
from the initial poses, the observed normals and the plausibility records."""

from __future__ import annotations

from dataclasses import dataclass

from spore_core.assessment.plausibility import DEFAULT_N_POINTS as DEFAULT_PLAUSIBILITY_POINTS

#: how per-axis class probabilities become actions at inference (:func:`spore_core.agent.actions.decode_actions`);
#: named here, not beside it, so that reading the options (every backend's settings) does not import torch
DECODINGS = ("greedy", "confident", "expected")

#: objects with fewer observed points than this are passed through unrefined
MIN_OBSERVED_POINTS = 20


@dataclass(frozen=True)
class RefineParams:
    """Options of :func:`spore_core.agent.refiner.refine` (the ``spore`` and ``spore_icp`` backends).

    Attributes:
        iterations: policy steps (10 as in the paper). 0: none, and no observed clouds are built (the polish
            alone, from the initial poses; an object is then active with ``min_points`` valid mask pixels).
        use_scoring: pick the best-scoring iteration per object (False: the last one).
        use_plausibility_channel: feed the signed surface distance (False zeroes it: the ablation).
        n_points: points per cloud; None = what the weights were trained with.
        polish_icp: run a short ICP from the chosen poses (the ``spore_icp`` backend).
        polish_iterations: ICP iterations of the polish, split over ``polish_schedule``. 12: with the ICP from the
            initial poses beside it (``init_icp_schedule``) as accurate on the validation seed (``bench/refine.py
            --seed 7``) as 20; the finest threshold alone (8 iterations) lost 0.9 ADD AUC on its heavy-tail set with
            hypotheses (50 frames), whose policy poses are farther off.
        polish_schedule: correspondence-threshold multipliers of the polish, coarse to fine (of 0.05 x diameter,
            generalized ICP on the visible model side, as the tuned baseline). The learned refiner leaves errors of
            a few millimetres, so the baseline's wide stages are not needed.
        polish_select: keep the polished pose only when its rendering score is at least the refined pose's (an
            ICP that slides off onto a neighbour or the table is then undone).
        polish_max_source_points: visible-source points per object in the polish (random subset, fixed seed).
        polish_render_stride: the polish ray-casts its visible source at every n-th pixel. It starts near the
            solution: 1024 points cast at every 2nd pixel (still denser than the 2.5 mm voxels) keep the bench's
            ADD AUC (93.3 against 93.4 for every pixel and 4096 points; 512 points gave 92.7) at half the work.
        polish_voxel_m: voxel size (metres) thinning the polish's observed target and visible source. 4 mm
            instead of the ICP baseline's 2.5 mm: on the validation split (``bench/tune_polish.py --setting voxel``,
            seed 7) the polish
            is as accurate with 4 or 5 mm (ADD AUC 94.6 / 94.7 against 94.5) at 0.65 / 0.55 of the CPU time,
            while the baseline, which starts farther off, loses 1.2 AUC at 4 mm; the smaller of the two is taken.
        polish_outlier_nb: neighbours of the statistical outlier removal of the polish's observed target (0 = none).
            20: the target is shared with the ICP from the initial poses, whose wide first stages reach the mask-edge
            flying pixels that pull a thin or flat object (a marker, scissors) off its surface; alone the polish
            is as accurate without it (``bench/tune_polish.py --setting outlier_nb``), at 2.5 ms per object less.
        polish_target_normals: normals of the polish's observed target
            (:attr:`spore_core.icp.settings.IcpSettings.target_normals`): "pca" (radius search) or "image" (the
            observed-normal image the scoring computes anyway).
        polish_target_stride: the polish's observed target takes the mask's pixels on every n-th row and column
            (:attr:`spore_core.icp.settings.IcpSettings.target_stride`; 1 = all).
        polish_source_normals: normals of the polish's visible source
            (:attr:`spore_core.icp.settings.IcpSettings.source_normals`): "render" (the hit triangles': exact, and
            no neighbour search per stage, which took a third of the frame's ICP time) or "knn".
        init_icp_schedule: correspondence-threshold multipliers (of 0.05 x diameter, coarse to fine) of a second
            batched generalized ICP that starts from the initial poses themselves; () = none. Its result competes
            with the policy's (polished) pose per object by the rendering score, so a good init that the policy
            moves off, or that a plain ICP refines further, is not given away (``bench/refine.py --tail detector``).
            It runs where the policy stepped or no polish runs (else the polish started from the same poses).
        init_icp_iterations: ICP iterations of that second ICP, split over ``init_icp_schedule``; its observed
            target is the polish's (``polish_*`` voxels, outlier removal, normals), made once per frame.
        init_icp_max_turn_deg: the ICP from the initial poses competes only where it turned its start by at most
            this many degrees (0 = no limit): a detector-grade init is a few degrees off, and from a gross one
            (45-75 degrees, a flip) the ICP reaches a pose that may score well and still be wrong.
        init_icp_tolerance: the ICP from the initial pose is kept over the policy's (polished) pose unless that one
            scores more than this above it: of two poses the depth explains as well, the one refined from the
            detector's own. 0.005: on two validation seeds' detector sets (7 and 8, noisy masks) one object fewer
            ended more than 5 mm worse than the better of its init and a plain ICP's result (3 -> 2 and 5 -> 4;
            on a pitcher base the two poses were 20 mm apart and 0.003 apart in score), the ADD AUC within 0.06
            on every set.
        init_margin: rendering score a refined pose must gain over the initial pose's to replace it (0 = any gain;
            applied where the ICP from the initial poses competes). A detector's pose that the depth cannot
            clearly improve is returned as given: on the validation seed's detector set (``bench/refine.py --tail
            detector --seed 7``) every object that ended more than 5 mm worse than its init had gained less than
            0.06, and margins of 0.08-0.12 left the fewest objects worse than their init or a plain ICP's result
            (noisy masks 4 -> 3 of 259, masks rendered at the inits 10 -> 5, none worse than its init), the ADD
            AUC slightly up on both and on the PoseCNN-like set; 0.1 is the middle of that range.
        normals_margin_px: the observed normals are computed in the bounding box of the objects' masks grown by
            this many pixels (zeros beyond it). 48 reaches past the scoring windows of the objects' masks; a
            tracked frame's masks are rendered at the start poses, whose candidates stay within a few pixels of
            them, and takes 16 (``spore_ros.pipeline.TRACKING_POLISH``).
        evaluate_plausibility: attach plausibility records of the returned poses.
        plausibility_points: model surface samples per object the plausibility classifies
            (:func:`spore_core.assessment.plausibility.evaluate_poses`' ``n_points``; its counts are over these).
            A tracked frame takes 512 (``spore_ros.pipeline.TRACKING_POLISH``): half the k-d tree queries, and the
            same loss flags on the tracking bench.
        min_points: objects with fewer observed inlier points are passed through.
        plane: (4,) camera-frame supporting plane to use instead of a RANSAC fit (e.g. from calibration).
        seed: seed of the point resampling (the refiner is deterministic for a given seed).
        decoding: how the per-axis class probabilities become a step (:func:`spore_core.agent.actions.decode_actions`);
            "expected" (nearest discrete step to the expected one) beats "greedy" argmax clearly for a policy
            trained on a CPU budget, because an unsure axis then takes a small step instead of a large one.
    """

    iterations: int = 10
    use_scoring: bool = True
    use_plausibility_channel: bool = True
    n_points: int | None = None
    polish_icp: bool = False
    polish_iterations: int = 12
    polish_schedule: tuple[float, ...] = (2.0, 1.0)
    polish_select: bool = True
    polish_max_source_points: int = 1024
    polish_render_stride: int = 2
    polish_voxel_m: float = 0.004
    polish_outlier_nb: int = 20
    polish_target_normals: str = "pca"
    polish_target_stride: int = 1
    polish_source_normals: str = "render"
    init_icp_schedule: tuple[float, ...] = ()
    init_icp_iterations: int = 12
    init_icp_max_turn_deg: float = 10.0
    init_margin: float = 0.0
    init_icp_tolerance: float = 0.0
    normals_margin_px: int = 48
    evaluate_plausibility: bool = True
    plausibility_points: int = DEFAULT_PLAUSIBILITY_POINTS
    min_points: int = MIN_OBSERVED_POINTS
    plane: tuple[float, float, float, float] | None = None
    seed: int = 0
    decoding: str = "expected"

    def __post_init__(self) -> None:
        if self.decoding not in DECODINGS:
            raise ValueError(f"decoding must be one of {DECODINGS}, got {self.decoding!r}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.n_points is not None and self.n_points < 16:
            raise ValueError(f"n_points must be >= 16, got {self.n_points}")
        object.__setattr__(self, "polish_schedule", tuple(float(m) for m in self.polish_schedule))
        object.__setattr__(self, "init_icp_schedule", tuple(float(m) for m in self.init_icp_schedule))
        if self.init_icp_schedule and self.init_icp_iterations < len(self.init_icp_schedule):
            raise ValueError(
                f"init_icp_iterations ({self.init_icp_iterations}) must be >= the number of "
                f"init_icp_schedule stages ({len(self.init_icp_schedule)})"
            )
        if self.polish_iterations < len(self.polish_schedule):
            raise ValueError(
                f"polish_iterations ({self.polish_iterations}) must be >= the number of "
                f"polish_schedule stages ({len(self.polish_schedule)})"
            )
        if not (self.init_margin >= 0 and self.init_icp_tolerance >= 0):
            raise ValueError(
                f"init_margin and init_icp_tolerance must be >= 0, got {self.init_margin} and {self.init_icp_tolerance}"
            )
        if self.min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {self.min_points}")
        if self.plausibility_points < 3:
            raise ValueError(f"plausibility_points must be >= 3, got {self.plausibility_points}")
        if self.polish_target_stride < 1 or self.normals_margin_px < 0:
            raise ValueError(
                f"need polish_target_stride >= 1 and normals_margin_px >= 0, got "
                f"{self.polish_target_stride} and {self.normals_margin_px}"
            )
