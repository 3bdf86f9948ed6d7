"""The navigation room's tolerances, in one object (trimesh's ``tol`` is the model).

Every refusal threshold and default a user relies on for a safe screw is here, once; the
planner, the registration, guidance and the command line read them from :data:`TOL`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NavigationTolerances:
    """Attributes (mm)

    fle_mm : the fiducial localisation error a tracked pointer is stated with, RMS (NDI Polaris
        class, docs/design.md section 8); also the simulated pointer's.
    margin_mm : the planner's required screw-to-cortex margin past the full-entry station.
    max_tre_mm : registration refuses a predicted TRE beyond this at any target (paired points:
        Fitzpatrick's RMS; 2D/3D: the ``fluoro_predicted_tre_quantile`` value).
    max_reference_shift_mm : guidance refuses (exit 3) when a bone-fixed check point moved more
        than this since registration.
    max_tool_error_mm : guidance refuses (exit 3) when the tube check disagrees with the tube's
        calibration by more than this.
    max_icp_change_mm : a surface (ICP) refinement that moves the vertebra more than this is
        reported, not applied.
    tube_design_mm, tube_design_deg : a tube calibration's tip and axis may lie this far from
        where the robot's design (guide tube, marker-array mounting) puts them; beyond, it is
        another tool's calibration or the array moved on the tool interface.
    standoff_mm : the tube tip stands this far before the entry point.
    margin_range_mm, tre_range_mm, fle_range_mm, reference_shift_range_mm,
    tool_error_range_mm, standoff_range_mm : what the command line accepts for these thresholds
        (lower bound excluded for thresholds: 0 or NaN would switch a check off; upper bounds
        where a larger value would no longer protect a pedicle screw, whose margin is ~1 mm).
    min_wall_hu : the mean CT value along a planned screw's wall is bone's (cancellous 150-400,
        cortex beyond 1000 HU); below this (fat is about -100) the CT is not the plan's.
    live_stale_s : a tool not updated for this long is STALE (SlicerIGT Watchdog's convention).
    live_no_data_s : no message at all for this long: the tracker is treated as gone (NO_TRACKER)
        even when its connection has not closed.
    off_plan_mm, off_plan_deg : the guide tube is OFF_PLAN when the planned entry lies further
        from its axis, or its axis is further from the trajectory.
    off_plan_exit : and stays OFF_PLAN until both are below this fraction of them (hysteresis:
        a tube held at the boundary does not chatter).
    reference_moved_mm : a live session latches REFERENCE_MOVED when the pointer, held on a
        registration check point, finds it further than this from where registration saw it.
        The demo world with nothing wrong touches its check point up to 0.79 mm off (median
        0.70, 20 tracker set-ups, 120 touches; 0.16/0.30 mm with the check point's true
        position: the drift is the registration's error at the check point, then the pointer's
        calibration, the tracker least; docs/results.md): the limit is twice its maximum.
    check_capture_mm, check_dwell_s, check_still_mm : a pointer tip within this distance of a
        registration check point, held still (within ``check_still_mm``) for ``check_dwell_s``,
        is a touch of that point: the shift from where registration saw it is measured.
    settle_s, settle_mm : the tube counts as settled (a correction may be computed) when the
        mean of its tip over the later half of the last ``settle_s`` is within ``settle_mm`` of
        the earlier half's.
    correction_retry_s : a correction is computed again after this long if the tube did not
        move after the last one.
    min_pivot_frames, min_pivot_spread_deg, max_pivot_rms_mm : a pivot calibration needs this
        many frames spread over this rotation about the divot, and refuses a fit whose tip
        moves more than this RMS (the tip slipped, or the divot is not a point).
    min_tube_frames, min_tube_span_mm, max_tube_rms_mm : a tube calibration needs this many
        frames over this length of the tube, and refuses points further than this RMS off one
        line (the pointer left the tube, or the robot moved during the slide).
    collinearity_ratio : fiducials whose second principal spread is under this fraction of the
        first are a line: registration refuses them (the rotation about it is undetermined).
    duplicate_fiducial_mm : two fiducials closer than this are one touched twice.
    min_fiducial_span_mm : fiducials on a spine span 50-500 mm; a set within this is in metres.
    p_refuse : the false-refusal probability of each statistical check of a registration on
        good data (FRE against the stated FLE, an outlier's leave-one-out, coplanarity).
    min_fiducials : the fewest fiducials left after excluding outliers.
    swap_fle_factor : an inter-point distance disagreement over this times the FLE (+ 0.2 mm)
        is not noise: two fiducials' names swapped.
    coplanar_factor : a set's RMS distance from its plane must reach this many FRE bounds for a
        mirror image to be told from the set.
    p_fle : the two-sided probability outside the FLE range a registration's residuals
        give (chi-square): a stated FLE outside it is implausible and named.
    max_fle_mm : residuals showing an FLE beyond this are not localisation error (no tracked
        pointer on fiducials is this bad): fiducials moved or were touched in the wrong places.
    icp_rmse_fle_factor, icp_rmse_floor_mm : a surface refinement is applied only when its ICP
        inlier RMSE is under ``icp_rmse_fle_factor`` x FLE + ``icp_rmse_floor_mm`` (as good as
        a pointer on bone can be).
    min_fluoro_similarity : a 2D/3D registration's floor: its gradient correlation with the
        shots at the joint optimum must reach this, over the shots and in each one (1:
        identical gradients; with more than ``fluoro_joint_floor_shots`` shots, each one
        registered alone instead). A sanity check, not the decision: the tracked C-arm's pose
        error (0.2 mm / 0.05 deg at its marker) leaves no pose matching both shots, and right
        poses score 0.86-0.98 there on independent shots, wrong ones up to 0.92 (a start at
        the neighbouring vertebra: docs/results.md); front to back, one shot 0.73.
    min_fluoro_view_similarity : the decision: each shot registered alone from the joint
        optimum (translation across its beam, rotation about it: what one view constrains and
        what the tracker's error moves) must explain its image to this, the shots' mean. On
        group 0 of ``bench_fluoro_independent`` (the tuning seeds, both kinds of shot): right
        poses 0.958-0.981 (the tracker's error absorbed: a joint 0.89 became 0.975), a start
        at the neighbouring vertebra 0.880 and 0.928 (its shape is no pose error); set between,
        nearer the right poses (a false accept is the worse error).
    min_fluoro_oblique_view_similarity : an oblique shot's part in that mean
        (:meth:`fluoro_shot_bounds`: the shots' mean own similarity must reach the mean of
        their kinds' bounds, so an AP and a lateral are judged exactly as before). A beam
        further than ``fluoro_oblique_deg`` from both the CT's AP and lateral axes sees the
        pedicles, the body and the facets overlap, and its DRR explains its image less well at
        the right pose (alone 0.90-0.92 where an AP or a lateral reaches 0.94-0.99: s6-35's
        rows). Set on ``bench_fluoro_shot_sets``' tuning group 21 (seeds ``[35, 21, k]``, 6
        trials, independent shots, three and four shots: 18 obliques at right poses alone
        0.909-0.914) as the AP and lateral bound was on group 0: the margin that bound keeps
        below the lowest right pose (0.013 under 0.958), here under 0.909. The neighbouring
        vertebra's obliques (the wrong pose that looks alike, trial 0 from L4 and L2) lay at
        0.836-0.876 alone, their sets' means 0.872-0.903 against bounds of 0.921-0.929.
    fluoro_oblique_deg : a shot is an oblique when its beam (at the optimum, in the CT) lies
        further than this from both the CT's AP (y) and lateral (x) axes: an AP or a lateral
        aimed by eye lies within a few degrees of its axis, a planned oblique or a cranial tilt
        30-45 deg off it.
    fluoro_joint_floor_shots : up to this many shots the floor ``min_fluoro_similarity`` holds
        in each shot at the joint optimum; with more it holds in each shot registered alone.
        Two shots' joint pose has as many parameters as their views constrain (each three in
        its plane), so it absorbs each shot's tracking error and a shot under the floor there
        is a shot that disagrees; three or more over-determine it, and each keeps its own
        tracking error (0.2 mm / 0.05 deg) in its joint figure: an oblique at a right joint
        pose 0.74-0.78 in s6-35's group 1, alone 0.91-0.92.
    max_fluoro_view_disagreement_mm : and each shot's own optimum must lie within this of the
        joint one (the targets' largest move, in its detector's plane): two shots' tracking
        errors differ by 0.57 mm per axis at the isocentre (0.2 mm and 0.05 deg at 400 mm,
        each shot), whose 2-D difference exceeds 2.0 mm with probability 0.002; 0.1-0.9 mm
        measured. Beyond, the shots' poses disagree (the reference moved between them).
    fluoro_predicted_tre_quantile : a 2D/3D registration is refused when the tracked C-arm's
        stated error budget, propagated through its shots' geometry
        (:mod:`navigation.imaging.fluoro_uncertainty`), predicts a larger error than
        ``max_tre_mm`` (the one limit on a registration's predicted TRE, paired points or
        2D/3D; ``register --max-tre-mm``) at the targets at this quantile: what the images
        cannot see (the shots' shared pose error) bounded before it is trusted.
    carm_tracking_sigma_mm, carm_tracking_sigma_deg : the C-arm marker's tracking error a
        user states when none is given (``register --fluoro --carm-tracking-error``): per
        axis RMS, at the marker, each shot; an optical tracker's marker array (NDI Polaris
        Vega: 0.12 mm RMS for one marker over its volume; an array's pose a few tenths of a
        mm and hundredths of a degree).
    fluoro_image_sigma_mm : the 2D/3D registration's own error in the predicted TRE
        (:func:`navigation.imaging.fluoro_uncertainty.image_sensitivity`): each shot's image
        match off by this much per axis (mm, RMS, at the targets' centre, independent between
        shots) through the same least-squares map as the tracker's error: what the DRR's
        difference from the real projector (scatter, beam hardening, blur, the CT's noise)
        and the optimiser's stop leave. The moment estimate of the TRE's excess over the
        realised tracker error through the map, on tuning rows (groups 0, 1 and 21 of the
        independent-shot benchmarks, and 3 rows of group 23; 2-4 shots, both kinds of shot;
        ``python -m benchmarks.fluoro_error_split fit ...``): 0.140 mm (2 shots, 76 rows) and
        0.145 mm (3 shots, 73 rows) at ``fluoro_oblique_weight``.
    fluoro_oblique_weight : in the predicted TRE's map, an oblique shot's weight in the match
        beside an AP's or a lateral's 1 (:func:`navigation.imaging.fluoro_uncertainty.
        shot_weights`): the product's gradient correlation of an oblique has a flatter optimum
        (it matches at 0.91, the AP and the lateral at 0.92-0.99), so it pulls the joint
        optimum less than its bone's reprojection would, and the tracker's error of the AP and
        the lateral is averaged less than equal weights predict (group 22's trial 38: 1.0 mm
        from the tracker against 0.71 mm predicted with equal weights). The weight that best
        explains the tuning rows' TRE from their realised tracker error
        (``fluoro_error_split fit``; the same rows: the RMS of TRE - mapped, three and four
        shots pooled, falls from 0.114 mm at 1 to 0.079 mm at 0.3, the least of 1-0.3).
    min_fluoro_view_deg : 2D/3D registration needs shots whose beams lie at least this far
        apart (two shots along one beam constrain nothing along it).
    min_shot_attenuation, max_shot_saturated : a C-arm shot shows the patient only when some
        of its pixels see a line integral beyond this (fat and skin alone give ~0.1), and no
        more than this fraction of them sit at the top of its window.
    ct_bone_hu, ct_air_hu : a volume is a CT in HU only when it holds bone above
        ``ct_bone_hu`` and air below ``ct_air_hu`` (a label map or a CT stored without its
        rescale slope does not).
    dicom_position_mm : a DICOM series' slices must lie this close to an even stack along the
        normal of their orientation (uneven spacing, two at one position, a gantry tilt's
        in-plane drift are refused beyond it).
    max_carm_rms_px, max_carm_sid_change : a C-arm calibration (``carm-calibrate``) is
        accepted only when its beads reproject within this RMS (px; ~0.1 px from noise alone)
        and its SID lies within this fraction of the C-arm's design (a larger change is another
        C-arm's or another phantom's file).
    max_carm_bead_px : and only when every bead's shadow lies within this of where the fit
        puts it (the largest 0.26-0.42 px over six simulated units; beyond, the blob taken for
        the bead is something else).
    max_projection_skew, max_pixel_aspect : a shot's ``P`` is a flat detector's only when its
        intrinsics' skew is within this fraction of the focal length and its two focal lengths
        agree within this fraction (square pixels): the projector renders no other; at 1e-3
        the image's edge moves under 0.3 px on a 512 px detector.
    max_fluoro_change_mm : and only when it moves the targets less than this from its start
        (a start is within ~10 mm; the next vertebra, which looks alike, 25-35 mm away).
    fluoro_ambiguity_margin : a start searched for (no ``--init``) is refused when two distinct
        optima's gradient correlations at the coarsest level lie within this of each other.
    postop_search_mm : the post-operative check looks for a screw's metal within this of where
        its plan projects (at the patient); further is another screw's.
    postop_metal_fraction : a pixel is metal when its top-hat exceeds this fraction of the
        titanium a ray across the screw's axis meets (``mu d``).
    postop_max_misfit : the fitted screws must explain their shots' metal to this RMS fraction
        (residual beyond the shots' own quantum noise over metal, in the screws' region;
        issue 35, s8: the noise taken out); beyond, the shots are of other C-arm poses or other
        times, or the CT is not the plan's. Two views see a screw's inconsistency only along
        what both see: its lateral shot 4 mm further along the axis scores 0.30, 8 mm 0.40
        (tests/test_postop_noise.py's geometry).
    postop_min_similarity : a post-operative shot, once aligned to its CT, must match the CT's
        DRR to this gradient correlation (metal replaced by anatomy, a quarter resolution; 0.998
        in the benchmark's shots, 0.82-0.89 for its CT upside down or front to back).
    postop_max_shift_mm : a shot's anatomy may lie this far (at the screws) from where its
        pose and the registration put it, and is aligned; beyond, another pose or another
        patient's registration (a registration is refused beyond a 2 mm predicted TRE).
    postop_length_mm : a measured screw's length must be its catalogue length within this.
    postop_entry_mm, postop_angle_deg : a measured screw is on plan when its head lies within
        this of the planned entry and its axis within this of the planned one.
    postop_head_width_mm, postop_head_height_mm : the largest polyaxial head (tulip) the check
        expects behind a screw's entry, across and along the axis (the usual tulips are
        ~10-13 mm across, ~12-15 mm tall): the region the alignment of a shot to its CT
        leaves out with the shanks (:mod:`navigation.imaging.screw_heads`).
    postop_head_margin_mm : what that region is grown by (all round, and past the entry): the
        screw's start error, the tulip's angle on the shank, the detector's blur.
    postop_band_mm : a post-operative shot is compared with its CT (the anatomy's line fit,
        the alignment, the similarity) only within this of its planned screws' projections
        (at the patient): tissue far from them, beyond the CT's field, does not decide.
    max_posterior_offset_deg : the anatomy's posterior axis may lie this far from the mesh
        file's +y (LPS); beyond, the file is in another frame and planning refuses it.
    tracker_range_mm : a tracked marker's possible distance from the optical tracker's origin
        (NDI Polaris measures from 0.56 to 3 m; the bounds are wider, so that only what cannot
        be a tracker's pose is refused): closer than 20 mm is metres written as mm (a marker
        inside the camera), beyond 10 m another unit or another frame's pose.
    """

    fle_mm: float = 0.25
    margin_mm: float = 1.0
    max_tre_mm: float = 2.0
    max_reference_shift_mm: float = 1.0
    max_tool_error_mm: float = 0.75
    max_icp_change_mm: float = 2.0
    tube_design_mm: float = 15.0
    tube_design_deg: float = 15.0
    standoff_mm: float = 20.0
    margin_range_mm: tuple[float, float] = (0.0, 5.0)
    tre_range_mm: tuple[float, float] = (0.0, 5.0)
    fle_range_mm: tuple[float, float] = (0.0, 5.0)
    reference_shift_range_mm: tuple[float, float] = (0.0, 3.0)
    tool_error_range_mm: tuple[float, float] = (0.0, 3.0)
    standoff_range_mm: tuple[float, float] = (0.0, 100.0)
    min_wall_hu: float = -100.0
    live_stale_s: float = 0.5
    live_no_data_s: float = 2.0
    off_plan_mm: float = 1.0
    off_plan_deg: float = 1.5
    off_plan_exit: float = 0.8
    reference_moved_mm: float = 1.6
    check_capture_mm: float = 5.0
    check_dwell_s: float = 0.3
    check_still_mm: float = 0.5
    settle_s: float = 0.5
    settle_mm: float = 0.2
    correction_retry_s: float = 2.0
    tracker_range_mm: tuple[float, float] = (20.0, 10000.0)
    min_pivot_frames: int = 10
    min_pivot_spread_deg: float = 10.0
    max_pivot_rms_mm: float = 1.0
    min_tube_frames: int = 6
    min_tube_span_mm: float = 20.0
    max_tube_rms_mm: float = 0.5
    collinearity_ratio: float = 0.05
    duplicate_fiducial_mm: float = 0.5
    min_fiducial_span_mm: float = 2.0
    p_refuse: float = 0.001
    min_fiducials: int = 4
    swap_fle_factor: float = 5.0
    coplanar_factor: float = 2.0
    p_fle: float = 0.01
    max_fle_mm: float = 1.0
    max_posterior_offset_deg: float = 75.0
    min_fluoro_similarity: float = 0.80
    min_fluoro_view_similarity: float = 0.945
    min_fluoro_oblique_view_similarity: float = 0.896
    fluoro_oblique_deg: float = 15.0
    fluoro_joint_floor_shots: int = 2
    max_fluoro_view_disagreement_mm: float = 2.0
    max_fluoro_change_mm: float = 18.0
    fluoro_predicted_tre_quantile: float = 0.95
    carm_tracking_sigma_mm: float = 0.2
    carm_tracking_sigma_deg: float = 0.05
    fluoro_image_sigma_mm: float = 0.14
    fluoro_oblique_weight: float = 0.3
    max_carm_rms_px: float = 0.5
    max_carm_sid_change: float = 0.05
    max_carm_bead_px: float = 1.0
    max_projection_skew: float = 1e-3
    max_pixel_aspect: float = 1e-3
    fluoro_ambiguity_margin: float = 0.03
    min_fluoro_view_deg: float = 30.0
    min_shot_attenuation: float = 0.2
    max_shot_saturated: float = 0.2
    ct_bone_hu: float = 200.0
    ct_air_hu: float = -500.0
    dicom_position_mm: float = 0.05
    postop_search_mm: float = 6.0
    postop_metal_fraction: float = 0.5
    postop_max_misfit: float = 0.3
    postop_min_similarity: float = 0.95
    postop_max_shift_mm: float = 5.0
    postop_length_mm: float = 3.0
    postop_entry_mm: float = 2.0
    postop_angle_deg: float = 5.0
    postop_head_width_mm: float = 13.0
    postop_head_height_mm: float = 15.0
    postop_head_margin_mm: float = 2.0
    postop_band_mm: float = 20.0
    icp_rmse_fle_factor: float = 3.0
    icp_rmse_floor_mm: float = 0.5

    def fluoro_shot_bounds(self, oblique) -> tuple[bool, float, float]:
        """A 2D/3D registration's image bounds for its shot set, ``oblique`` a bool per shot
        (:func:`navigation.imaging.fluoro_similarity.oblique_views`): whether each shot's
        floor ``min_fluoro_similarity`` holds at the joint optimum (True) or in each shot
        registered alone (``fluoro_joint_floor_shots``), the floor, and the bound on the mean
        of the shots' own similarity (the mean of each shot's kind's bound: an AP and a
        lateral give ``min_fluoro_view_similarity`` itself)."""
        own = [
            self.min_fluoro_oblique_view_similarity if o else self.min_fluoro_view_similarity
            for o in oblique
        ]
        joint = len(own) <= self.fluoro_joint_floor_shots
        return joint, self.min_fluoro_similarity, sum(own) / len(own)


TOL = NavigationTolerances()
