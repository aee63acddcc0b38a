# deepcloth default configuration: every key, its default and what it means.
# Override with --config FILE (same layout, any subset) or --set section.key=value.

body:
  # Body model: "anny" (default, ships with deepcloth), "smpl" or "smplx" (needs model_path).
  model: anny
  # SMPL / SMPL-X model file (.npz, converted once with `deepcloth body convert` from a .pkl).
  model_path: ''
  # "neutral", "female" or "male": Anny's default gender phenotype (0.5, 1.0, 0.0); for SMPL the
  # gender of the supplied file (informational, the file decides).
  gender: neutral
  # Anny skeleton: "default" (Anny's own rig: align fits it, BVH / DeepMimic motions are retargeted
  # to it and the training data use it) or "cmu_mb" (Anny's CMU-named 31-bone rig; motions play on
  # it too).
  rig: default
  # SMPL / SMPL-X only: UV atlas file (.npz with `vt`, `ft`, or an .obj with vt/f) for the body UV
  # layout.
  uv_path: ''
  # Zero pose = T-pose (arms horizontal along ±X); false keeps the model's own rest pose (Anny's
  # A-pose).
  tpose: true
  # SMPL / SMPL-X only: how many shape coefficients (betas) to use.
  num_betas: 10

# How garments become UV maps and back (paper sections 4, 5 and 9; docs/representation.md).
representation:
  # Map size R in texels per side (64, 128 and 256 are tested; any R >= 16 works).
  resolution: 128
  # Continuous mask encoding: 'plain' bi-distance transform (Eq. 1), or its 'truncated' and 'cosine'
  # variants (Fig. 16).
  field_variant: plain
  # Truncation width (UV units) of the truncated and cosine field variants.
  field_tau: 0.0625
  # Body atlas: rounds of one-ring averaging of the body normals that give the ray (and decoding)
  # directions; 0 uses the plain area-weighted normals.
  normal_smoothing: 0
  # Body atlas: farthest normal distance (m) a body ray looks for the garment at.
  max_distance: 0.1
  # Body atlas: the same for jumpsuits (looser over the seat).
  max_distance_jumpsuit: 0.12
  # Skirts and dresses encoded on the body atlas (the paper's SMPL-UV ablation): the same.
  max_distance_skirt: 0.35
  # Body atlas: rays start this far (m) behind the body surface, so garments that sink slightly into
  # the body are still found.
  back_offset: 0.01
  # Body atlas: passes of the texel-side nearest-point fallback that closes gaps where rays miss a
  # garment that is there (0 turns it off).
  fill_missed: 8
  # Cylinder layout: height (m) above the root joint of the disk centre for skirts (paper: 0.2).
  cylinder_y0: 0.2
  # Cylinder layout: the same for dresses (above the shoulders, so the bodice maps inside the disk).
  dress_y0: 0.65
  # Cylinder layout: height range (m) below the disk centre mapped to the disk radius.
  drop_max: 1.3

# Scan cleanup: units and up axis, mesh repair, point-cloud reconstruction.
cleanup:
  # Units of the scan file; auto picks the unit that makes the person 0.5-2.5 m tall.
  units: auto
  # Up axis of the scan file; auto detects it from the body's shape (feet wider than the head).
  up: auto
  # Decimate meshes with more faces than this (quadric edge collapse); 0 keeps every face.
  target_faces: 200000
  # Meshes with more faces than this are first thinned by fast quadric simplification (seconds and
  # linear memory) to about twice target_faces, before repair and the careful decimation; 0 never
  # thins.
  prethin_faces: 1000000
  # Vertices closer than this (millimetres) are merged into one.
  merge_distance_mm: 0.1
  # Floating pieces whose surface area is below this fraction of the largest piece are removed.
  min_component_fraction: 0.01
  # Point clouds: neighbours used by statistical outlier removal (0 disables it).
  outlier_nb_neighbors: 20
  # Point clouds: points farther than this many standard deviations of the mean neighbour distance
  # are outliers.
  outlier_std_ratio: 2.0
  # Point clouds without normals: neighbours used to estimate and orient normals.
  normal_neighbors: 30
  # Point clouds: octree depth of the Poisson reconstruction (9 resolves about 4 mm on a person).
  poisson_depth: 9
  # Point clouds: Poisson vertices below this quantile of the sample density are trimmed away.
  poisson_density_quantile: 0.02
  # Point clouds with more points are evenly thinned to about this many before reconstruction.
  max_points: 300000

# The body fit: point sampling, optimisation steps, energy weights, refusal of what is not a person.
align:
  # Scan points sampled for the fit (vertices drawn with probability proportional to their area;
  # uniformly from a point cloud).
  scan_points: 4000
  # Body points sampled (area-weighted, on the body at the default shape) and skinned at every
  # optimisation step.
  body_points: 2500
  # Adam steps of the three coarse-to-fine stages (bones to shoulders, hips and spine; then elbows,
  # knees, neck and head; then wrists and ankles). The first stage runs from up to four starts, the
  # second from the best two, the third from the best one.
  steps: [80, 80, 100]
  # Rigid steps (rotation and translation) for each refined initial hypothesis (the best three of 8
  # orientations x 5 arm poses, and the best of every other arm pose).
  init_steps: 30
  # Weight of body points poking out of the scan surface by more than 3 mm along its normal (squared
  # metres, scaled by 1e4; 3 % of it in the first stage): the body may sit inside loose clothes but
  # not poke out of them.
  outside_weight: 1.0
  # Weight of the robust (Geman-McClure) pull of body points towards the scan (weak: loose clothes
  # allowed).
  inside_weight: 0.3
  # Weight of the robust (Geman-McClure) scan-to-body term.
  scan_weight: 1.0
  # Pull of scan points outside the body relative to points the body pokes through (which weigh 1):
  # clothes and hair stand off the skin.
  clothes_weight: 0.7
  # Final Geman-McClure scale (m) of both robust terms, annealed from 8 cm over the first two
  # stages.
  robust_sigma: 0.03
  # Weight of the pose prior (mean squared axis-angle of the optimised bones, root excluded).
  pose_prior: 0.002
  # Weight of the shape prior (squared distance of the shape from the body's default shape).
  shape_prior: 0.002
  # Also optimise a global scale (written to fit.json as ``scale``); otherwise the scale is 1 and
  # only a closed-form best scale is reported (align's metric ``scale_check``).
  fit_scale: false
  # Refuse the scan as 'not a person' when the 30 % of its points nearest the fitted body stay
  # farther than this from it (skin and tight clothes must fit; a skirt or a coat may stand off).
  max_residual_mm: 20.0
  # A scan point farther than this from the fitted body, whose nearest body point lies on an arm or
  # on the trunk above the pelvis, is *unexplained*: no garment stands that far off the arms and
  # chest, but a limb the fit lost does (an arm left inside the trunk). Skirts and coats below the
  # pelvis, which stand off the legs, are not counted. Given for a person 1.7 m tall; a shorter scan
  # (a child) gets a threshold shorter in proportion (``unexplained_mm()``).
  unexplained_mm: 60.0
  # Largest share of the scan's area that may be unexplained. Above it the fit starts again from the
  # other arm poses (each of the lost side's arms set to each initial arm pose, the stages that
  # follow run again) and keeps the start that explains the scan; a fit still above it is refused
  # (exit 65) rather than passed on with a limb lost. A restarted fit must leave at most a quarter
  # of it, the share at which the restarts stop as having explained the scan: its first fit had lost
  # a limb, and a restart that only gets under the threshold had not found it (seen: accepted at 1.0
  # % and 0.38 %, 61.5 and 30.3 mm off the true body; restarts that found the arm leave 0.0 %).
  max_unexplained: 0.01
  # Seed of the random draws (scan and body points, their subsets, the skinning check's pose).
  seed: 0

# The library's SegmentConfig (every segmentation knob) plus what only the stage uses.
segment:
  # Distance off the fitted body at which a point is as likely cloth as skin.
  cloth_threshold_mm: 2.5
  # Weight (m of evidence per m) of the local spread of the body distance, less ``roughness_mm``
  # (cloth wrinkles, skin follows the body): it separates tight cloth from skin the fit misses.
  roughness_weight: 2.0
  # Spread of the body distance over a two-ring at which the roughness cue is neutral.
  roughness_mm: 0.9
  # Width of the logistic ramp from skin to cloth around that threshold.
  cloth_ramp_mm: 1.0
  # Potts weight of the MRF (per edge, before the hem/crease attenuation).
  smoothness: 1.5
  # A change of body distance of this size across an edge halves its smoothness weight.
  hem_step_mm: 4.0
  # Extra distance off the body that hair needs beyond the cloth threshold.
  hair_extra_mm: 4.0
  # Re-centre the fitted head on the bare face (a least-squares translation) before hair is told
  # from skin: hair pulls the fitted head into itself.
  head_shift: true
  # Fraction of thigh-region points farther than ``skirt_gap_mm`` from the body that marks a skirt.
  skirt_fraction: 0.12
  # Distance from the legs beyond which a point over the thighs bridges them (a skirt).
  skirt_gap_mm: 40.0
  # Weight of the limb hem prior (garments run from the trunk to one hem along a limb).
  chain_weight: 1.0
  # Bin size (m) of the hem search along a limb.
  chain_step: 0.02
  # A scan point is on the underside of a hem where its normal points down along the trunk (out
  # along a limb) by this much more (cosine) than the body's normal under it.
  hem_lip_tilt: 0.35
  # Fraction of the cloth points in a 2 cm band of the trunk that must be hem undersides for a hem
  # running round the trunk (the top / legwear border; a top and a skirt without one are a dress).
  hem_min_fraction: 0.1
  # Smaller connected pieces of a label are merged into their surroundings.
  min_component: 150
  # Use vertex colours when the scan has them.
  use_colour: true
  # Weight of each class's colour model in the second labelling (scans with colour; 0.3 until
  # 2026-12-22, before the models came from the bare face and the cloth standing off the body).
  colour_weight: 1.0
  # Cost added to skin where a point's colour is unlike the bare face's (scans with colour).
  skin_colour_weight: 4.0
  # Distance from the face's colour (robust standard deviations, :func:`skin_colour_distance`) at
  # which a point is half-way to 'not skin' by colour.
  skin_colour_sigmas: 5.0
  # With colour, footwear is offered on the calves below the legwear's hem (knee socks under shorts)
  # where the colour is unlike the skin's and the cloth lies closer to the body than this.
  sock_max_mm: 8.0
  # With colour, two sets of cloth points whose mean colours lie this many pooled standard
  # deviations apart (:func:`colour_separation`) are two garments: a top and a skirt are never one
  # dress, also where no hem was found between them (seen: 0.07-0.14 for dresses, 2.5-10.8 for tops
  # and jackets over skirts); and where a top's sleeves differ so from its part on the trunk (a bib
  # over a shirt) the top's colour is the sleeves' (the legwear's, the legs').
  garment_colour_separation: 1.0
  # Refuse a scan whose median distance to the fitted body exceeds this (not a fitted person).
  max_body_distance_mm: 150.0
  # Garments with fewer faces are not written as meshes.
  min_garment_faces: 50

# The direct encode's settings plus the method.
encode:
  # Metres over which the skinning weights read from the fitted body are diffused across the scanned
  # garment before it is un-posed (0: the closest body point's weights as they are).
  unpose_smoothing: 0.02
  # Un-pose with the weights of body points that face the way the garment does (an arm hanging
  # against the torso does not carry the side of a shirt); False: the closest body point's.
  match_normals: true
  # Largest enclosed hole of the mask that is filled, as a fraction of the garment's texels (bigger
  # ones are taken to be openings).
  max_hole_fraction: 0.08
  # Radius (texels) of a morphological closing (island by island) that joins ragged mask edges
  # before holes are found; 0 (default): none — a closing of 1 texel capped trouser cuffs where the
  # hem meets the ankle's UV seam (bench/encode.py, ``closed``).
  close_texels: 0
  # Body atlas: texels whose garment lies closer to the fitted T-pose body than this (m), or inside
  # it (fit error: the body too wide there), are set to this distance, so the T-pose garment never
  # starts inside the body (0: keep the distances as measured).
  min_distance: 0.002
  # A lower garment whose hem stays this far (m) above the knee joints or higher is shorts.
  shorts_knee_margin: 0.03
  # How a scan garment reaches the garment space: 'direct' (inverse skinning and UV mapping of what
  # the scanner saw), 'infernet' (3DInferNet predicts the ParamNet code from the scan's points and
  # the fitted body; the garment is that code's decode, complete where the scan is not) or 'auto'
  # (per garment: where the scan covers less than ``auto_coverage`` of the garment InferNet expects,
  # the direct map completed with InferNet's decode where the scanner saw nothing; else direct;
  # measured better than direct on full and partial held-out scans). docs/pipeline.md.
  method: auto
  # 'auto' completes a garment with InferNet when the direct map covers less than this share of
  # InferNet's decoded mask (``garment.encode.scan_coverage``).
  auto_coverage: 0.85
  # 3DInferNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped
  # ones).
  weights_infernet_body_atlas: ''
  # 3DInferNet weights for skirts and dresses ('' = the shipped ones).
  weights_infernet_cylinder: ''
  # Give each garment its ParamNet code z and PCA coordinates s (what ``edit`` moves). Needs weights
  # of the garment's layout trained at the representation's resolution; where there are none the
  # code is left out and garments.json says why.
  code: true
  # ParamNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped ones).
  weights_body_atlas: ''
  # ParamNet weights for skirts and dresses ('' = the shipped ones).
  weights_cylinder: ''

# The edits and how they reach the garment.
edit:
  # Edits NAME=VALUE, e.g. sleeve_length=-0.5, looseness=+0.3, pc0=+1.5 or upper.hem_length=+0.2
  # (`deepcloth run --edit ...`); none: the garments pass through.
  edits: []
  # Carry the edit onto the directly mapped garment (its detail kept); False: the plain decode of
  # the edited code.
  keep_detail: true

# The motion, the skinning and the collision resolving (``CollisionConfig``'s fields).
animate:
  # m: vertices inside the body or closer than this move out to this distance along the body normal;
  # vertices farther out never move.
  margin: 0.004
  # Passes that smooth the push-out displacements over the garment, each followed by a re-projection
  # onto the margin (the body is a hard constraint); 0 only projects.
  smoothing_passes: 3
  # Per pass, how far (0–1) a moved vertex's displacement blends toward the one-ring average.
  smoothing_weight: 0.5
  # m: a vertex deeper than this inside the body counts as penetrating (the reported figure).
  depth: 0.002
  # How garments move: 'lbs' (skinning with the body's weights + collision resolving) or 'animnet'
  # (AnimNet corrects the skinned garment frame by frame, then the same collision resolving;
  # docs/animnet.md).
  method: lbs
  # AnimNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped ones).
  weights_body_atlas: ''
  # AnimNet weights for skirts and dresses ('' = the shipped ones).
  weights_cylinder: ''
  # A built-in clip (``deepcloth motion list``; a short name such as 'walk' picks the one clip it
  # ends), or a .bvh, DeepMimic .txt or pose .npz file.
  motion: walk
  # Frames per second of the animation.
  fps: 30.0
  # Length of the clip excerpt after the blend from the scan's pose.
  seconds: 3.0
  # Where the excerpt starts in the clip (s).
  start: 0.0
  # Cut the animation to this many frames (0: all of blend + excerpt).
  frames: 0
  # Blend from the scan's fitted pose into the clip's first frame.
  blend_seconds: 0.5
  # Metres over which the body's skinning weights are diffused across a garment.
  weight_smoothing: 0.03
  # The same for skirts and dresses (they follow both legs instead of tearing between them).
  loose_weight_smoothing: 0.15
  # Resolve garment-body collisions (False: plain skinning, for comparison).
  resolve: true
  # Write one PLY per frame per garment in ``frames/``.
  frame_plys: true
  # Write per-frame normals into the GLB (smooth shading that follows the motion, twice the file
  # size); without, viewers shade flat.
  glb_normals: false
  # Height in pixels of each view of the preview video (0: no rendering; the files are still
  # written, as a still of frame 0).
  video_size: 320
