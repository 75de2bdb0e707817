$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  lsfcorpus configuration. Relative paths are read from the working directory
  (snakemake --directory). Every key has a default; a misspelt key is an error.
type: object
additionalProperties: false
properties:
  captures:
    type: string
    description: "Folder with one sub-folder per actor holding its takes (.c3d, .trc or marker .csv). <IE|SE>_<emotion> takes train (IE) and score (SE) the annotators; any other take (neutral, reading_01, singing_01, ...) is synthesised, and labelled when the study is annotated (annotate.enabled). A take's manual annotation sits beside it (<stem>.eaf or <stem>.labels.csv); 'lsfcorpus check-study' lists what it finds."
    default: demo/captures
  rig:
    type: string
    description: Folder with the avatar's neutral OBJ and one OBJ per blendshape (stem = shape name).
    default: demo/rig
  rig_neutral:
    type: string
    description: File name of the neutral mesh inside the rig folder.
    default: neutral.obj
  rig_units:
    type: string
    enum: [mm, cm, m]
    description: Length unit of the rig's OBJ files (ICT-FaceKit is cm).
    default: cm
  marker_map:
    type: string
    description: CSV marker,vertex,role mapping capture labels to rig vertices (role face or head). An actor folder may hold its own marker_map.csv.
    default: demo/marker_map.csv
  emotions:
    type: array
    items: {type: string, pattern: "^[a-z][a-z0-9_]*$", not: {const: neutral}, description: "An emotion name, not 'neutral' (the label of the frames between expressions, always there)."}
    minItems: 2
    uniqueItems: true
    description: Emotion names; take stems are <IE|SE>_<emotion>. Labels are these plus 'neutral'.
    default: [joy, surprise, anger, fear, sadness, disgust]
  annotation_tier:
    type: string
    minLength: 1
    description: ELAN tier holding the manual emotion labels.
    default: emotion
  seed:
    type: integer
    minimum: 0
    description: Seed for every random choice (demo generation, HMM initialisation); recorded in outputs.
    default: 2016
  demo:
    type: object
    additionalProperties: false
    description: Built-in demo corpus (written by 'lsfcorpus demo' when the captures folder is absent).
    default: {}
    properties:
      out:
        type: string
        description: Folder the demo is written to (rig/, captures/, marker_map.csv).
        default: demo
      n_actors: {type: integer, minimum: 2, maximum: 20, default: 2, description: Number of demo actors.}
      rate_hz: {type: number, minimum: 10, default: 200.0, description: Capture frame rate in Hz.}
      noise_mm: {type: number, minimum: 0, default: 0.5, description: Marker noise standard deviation.}
      duration_scale: {type: number, minimum: 0.1, maximum: 10, default: 1.0, description: Scales every phase duration (small demos for tests).}
  markers:
    type: object
    additionalProperties: false
    default: {}
    description: Reading marker files.
    properties:
      csv_units: {type: string, enum: [mm, cm, m], default: mm, description: Units of plain CSV marker files (C3D and TRC carry their own).}
  stabilise:
    type: object
    additionalProperties: false
    default: {}
    description: Head stabilisation, gap filling and filtering.
    properties:
      max_gap_s: {type: number, minimum: 0, default: 0.1, description: Longest occlusion gap filled by interpolation; longer gaps stay missing.}
      lowpass_hz: {type: number, minimum: 0, default: 0, description: Zero-phase low-pass cutoff in Hz; 0 switches the filter off.}
      filter_order: {type: integer, minimum: 1, maximum: 8, default: 4, description: Butterworth order of the low-pass filter.}
      n_rigid: {type: integer, minimum: 3, default: 6, description: "Markers chosen, once per actor from all its takes (the least-moving ones), as the rigid set when the marker map has fewer than 3 head markers."}
      rigid_spread_mm: {type: number, exclusiveMinimum: 0, default: 2.5, description: "Largest spread of a rigid head marker, mm: p95-p5 over the actor's frames of its distances to the other head markers (5-frame moving mean against marker noise; median over the other markers). Less rigid head markers are dropped from stabilisation with a warning; at least 3 are kept."}
      head_frame_frames: {type: integer, minimum: 100, default: 2000, description: "Frames per take (evenly spaced) used to check rigidity and build the actor's reference head shape (results/headframe/{actor}.json)."}
  retarget:
    type: object
    additionalProperties: false
    default: {}
    description: Actor-to-avatar adaptation (eq. 1), an RBF fitted on the actor's neutral markers.
    properties:
      kernel: {type: string, enum: [cubic, thin_plate_spline], default: cubic, description: "RBF kernel, with a linear polynomial either way. cubic: phi(r) = r^3, eq. 1 as the paper writes it; thin_plate_spline: phi(r) = r^2 log r, which fits Facial-Sing.c3d better (held-out marker error 3.11 against 3.22 mm) and the demo about as well, but lowers the demo's leave-one-actor-out HMM accuracy (0.9735 against 0.9763; README, 'The retarget kernel')."}
  neutral:
    type: object
    additionalProperties: false
    default: {}
    description: Choice of each actor's neutral reference pose.
    properties:
      take: {type: string, default: neutral, description: Stem of a take recorded as neutral; used when the actor has it.}
      quiet_fraction: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.1, description: Fraction of the quietest IE frames (still, and closest to their common pose) whose median is the neutral pose when no neutral take or neutral annotation exists.}
  solve:
    type: object
    additionalProperties: false
    default: {}
    description: "Blendshape solve. Modes: temporal (default: hard bounds, l1 sparsity, Tikhonov toward 0 and a second-difference roughness over the take), sparse (the same frame by frame), paper (eq. 6 with eq. 4 exactly as written; 'both' is its former name), bounds and thinshell (its two halves), box (bounded least squares), none (plain least squares). See lsfcorpus.synthesis.solve."
    properties:
      mode: {type: string, enum: [temporal, sparse, paper, both, bounds, thinshell, box, none], default: temporal, description: "Solve mode (regularisation energies used); the report compares every mode on every take."}
      tikhonov:
        type: [number, string]
        oneOf: [{type: number, minimum: 0}, {type: string, enum: [auto]}]
        default: auto
        description: "Tikhonov strength toward 0 (sparse, temporal), in units of the data term. auto: chosen per actor by leave-markers-out cross-validation (results/strengths/<actor>.json)."
      l1:
        type: [number, string]
        oneOf: [{type: number, minimum: 0}, {type: string, enum: [auto]}]
        default: auto
        description: "l1 sparsity strength (sparse, temporal), in units of the data term. auto: cross-validated with tikhonov."
      temporal_s:
        type: [number, string]
        oneOf: [{type: number, minimum: 0}, {type: string, enum: [auto]}]
        default: auto
        description: "Roughness time constant tau of the temporal mode, s (penalty (tau*rate)^4 on second differences: a cut-off near 1/(2 pi tau) Hz). auto: chosen per actor by held-out-frame cross-validation."
      cv_folds: {type: integer, minimum: 2, default: 10, description: "Marker (and frame) folds of the strengths cross-validation (10: close to leaving one marker out; 5 biases the choice toward stronger priors, measured on Facial-Sing: median residual 1.72 mm against 1.57 mm)."}
      cv_rule: {type: string, enum: [min, one_se], default: min, description: "How the strengths cross-validation picks tikhonov and l1 among its candidates. min: the lowest held-out marker error; one_se: the sparsest (largest l1, then largest tikhonov) whose error exceeds the lowest by at most one standard error of its per-fold differences to it (paired over the marker folds). Measured (one_se against min): on the demo, rest-frame coefficient sum 0.93 against 1.17 (truth 0.95), shapes > 0.05 per frame 10.4 against 12.2, coefficient RMSE 0.0577 against 0.0569; on Facial-Sing.c3d, shapes > 0.05 per frame 9.5 against 16.3, median residual 1.71 against 1.57 mm. temporal_s is always the lowest held-out frame error."}
      cv_frames: {type: integer, minimum: 50, default: 600, description: "Frames of the per-frame strengths search: a regular subsample of the actor's takes."}
      cv_temporal_frames: {type: integer, minimum: 50, default: 1000, description: "Consecutive frames (of the actor's longest take) of the temporal_s search."}
      l_inf: {type: number, default: 0.0, description: Lower coefficient bound of eq. 4.}
      l_sup: {type: number, default: 1.0, description: Upper coefficient bound of eq. 4.}
      s: {type: number, exclusiveMinimum: 0, default: 0.05, description: Softness of the bounds energy (eq. 4).}
      alpha_bounds: {type: number, minimum: 0, default: 0.01, description: Weight of the bounds energy (eq. 4), relative to the data term per visible marker coordinate.}
      alpha_thinshell: {type: number, minimum: 0, default: 0.1, description: Weight of the thin-shell energy (eq. 5), dimensionless (G is rescaled so trace(G) = trace(DᵀD)/3m).}
      k_s: {type: number, minimum: 0, default: 1.0, description: Stretching stiffness in A = -k_s L + k_b L^2.}
      k_b: {type: number, minimum: 0, default: 1.0, description: Bending stiffness in A = -k_s L + k_b L^2.}
      min_visible: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.5, description: Fraction of face markers that must be visible for a frame to be solved.}
  quality_gates:
    type: object
    additionalProperties: false
    default: {}
    description: "Quality gates after the solve (rule gate, one per actor): a take over a limit stops the workflow with one line naming it, the number, the limit and the likely cause, or (on_fail: flag) is flagged in the corpus (quality_flag) and shown in red in the report. null switches a gate off."
    properties:
      median_residual_mm: {type: [number, "null"], exclusiveMinimum: 0, default: 5.0, description: "Largest median marker residual of a take (mm, avatar space)."}
      actor_median_factor: {type: [number, "null"], exclusiveMinimum: 1, default: 3.0, description: "A take's median marker residual may not exceed this many times the median of its actor's other takes (a take off on its own: head frame, relabelled markers)."}
      relative_floor_mm: {type: number, minimum: 0, default: 1.0, description: "The actor-relative test compares against at least this (mm): sub-millimetre medians differ by marker noise."}
      p95_residual_mm: {type: [number, "null"], exclusiveMinimum: 0, default: 15.0, description: "Largest 95th-percentile marker residual of a take (mm)."}
      max_invalid_fraction: {type: [number, "null"], minimum: 0, maximum: 1, default: 0.5, description: "Largest fraction of a take's frames left unsolved (too few visible markers)."}
      max_neutral_coef_mean: {type: [number, "null"], minimum: 0, default: 0.5, description: "Largest mean coefficient per shape over the actor's neutral frames (manual label neutral, or its neutral take); 0.5 is the midpoint of [0, 1], where eq. 4's bounds energy alone puts every coefficient: a face at rest sits near 0."}
      on_fail: {type: string, enum: [stop, flag], default: stop, description: "stop: a failing take fails the workflow before the corpus is written. flag: keep going; the take is flagged in the corpus, MANIFEST.json and the report."}
  quality:
    type: object
    additionalProperties: false
    default: {}
    description: "The report's comparison of the solve modes (results/quality/, one job per actor): every mode solved on a sample of each take, beside the corpus solve on the same frames."
    properties:
      window_s: {type: [number, "null"], exclusiveMinimum: 0, default: 2.0, description: "Seconds of consecutive frames compared around each take's most expressive frame and as many around its quietest (the ground truth's when known, else the corpus solve's); the temporal mode is solved on each window with a margin of six roughness time constants (at least 0.25 s) on either side. null: every frame of every take in every mode (slow: a full solve per mode)."}
  segment:
    type: object
    additionalProperties: false
    default: {}
    description: Segmentation of IE takes (3-state GMM-HMM per take).
    properties:
      n_states: {type: integer, minimum: 3, default: 3, description: Hidden states per take.}
      n_mix: {type: integer, minimum: 1, default: 20, description: Mixture components per state.}
      n_iter: {type: integer, minimum: 1, default: 30, description: EM iterations.}
      smooth_s: {type: number, minimum: 0, default: 0.02, description: "Gaussian temporal smoothing (s.d. in s) of the coefficients before fitting and decoding: white solver noise otherwise makes states split by noise and flicker frame to frame. 0 = off (the paper's raw coefficients)."}
      min_duration_s: {type: number, minimum: 0, default: 0.1, description: Shortest state run the Viterbi decoding allows (s); 0 = plain Viterbi.}
      dwell_s: {type: number, exclusiveMinimum: 0, default: 1.0, description: Expected state dwell time (s) of the optional Dirichlet transition prior.}
      dwell_prior_s: {type: number, minimum: 0, default: 0.0, description: Weight of the Dirichlet transition prior in seconds of pseudo-data per state; 0 = off (measured to change nothing once features are smoothed).}
      peaks: {type: string, enum: [repetitions, states], default: repetitions, description: "Which frames are peak. states: the HMM's most active state (the paper; weak repetitions then read transition, and a take without expression still gets a peak state). repetitions: the HMM's neutral state gives the take's neutral pose, and every repetition (a run rising above it by at least peak_min_height) is a peak on its own scale (its frames within peak_fraction of its height); a take without one has no peak and says so."}
      peak_fraction: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.5, description: "A repetition's frames at least this fraction of its height above neutral are peak; its other frames transition (peaks: repetitions)."}
      peak_min_height: {type: number, exclusiveMinimum: 0, default: 0.1, description: "Smallest rise above the take's neutral pose (displacement along the take's expression axis, its first principal axis, in coefficient units, smoothed over 0.05 s) that makes a repetition (peaks: repetitions); 8 times the neutral frames' noise when larger."}
      peak_min_hold_s: {type: number, minimum: 0, default: 0.4, description: "A repetition holds within peak_fraction of its height for at least this long (s); shorter rises (blinks) are not repetitions (peaks: repetitions). The demo's holds last 1 to 1.8 s."}
      boundary_tolerance_s: {type: number, exclusiveMinimum: 0, default: 0.2, description: A predicted boundary matches a manual one (one to one) when closer than this; unmatched ones count against the boundary F1.}
  train:
    type: object
    additionalProperties: false
    default: {}
    description: Per-class GMM-HMMs.
    properties:
      n_states: {type: integer, minimum: 1, default: 5, description: "Hidden states per class model (model_choice mode fixed; cv chooses among model_choice.states)."}
      n_mix: {type: integer, minimum: 1, default: 20, description: "Mixture components per state (model_choice mode fixed; cv chooses among model_choice.mixtures)."}
      n_seeds: {type: integer, minimum: 1, default: 3, description: Random restarts; the best likelihood is kept.}
      n_iter: {type: integer, minimum: 1, default: 30, description: EM iterations per restart.}
      covar_floor: {type: number, exclusiveMinimum: 0, default: 0.01, description: "Variance floor of the class models' Gaussians, in standardised feature units (1 = the pooled training variance of a shape): a shape that never moves inside a class would otherwise make any later movement of it infinitely unlikely. The sparse and temporal solves put exact zeros where the paper's solve put noise, so the floor is what keeps the models from over-confidence: measured on the demo with the temporal solve, SE frame accuracy of the HMM 0.838 at 0.001 and 0.927 at 0.01 (pooled), 0.891 and 0.912 (leave one actor out)."}
      frame_step: {type: integer, minimum: 1, default: 4, description: Train and decode on every n-th frame (200 Hz captures are highly redundant); labels are held over the skipped frames.}
      smooth_s: {type: number, minimum: 0, default: 0.02, description: "Gaussian temporal smoothing (s.d. in s) of the coefficients seen by the class models, the composite decoding and the discriminative annotator (the same for all; stored with the models and applied by annotate itself). 0 = off."}
      normalise: {type: string, enum: [none, neutral, range], default: range, description: "Per-actor normalisation of the coefficients before every model (results/features/<actor>.npz, from the actor's IE takes and their segmentation, no labels): none; neutral = subtract the actor's neutral pose (median of its neutral frames); range = also divide each shape by the actor's expression range (range_quantile-th percentile of its peak frames' distance to neutral)."}
      range_quantile: {type: number, exclusiveMinimum: 0, maximum: 100, default: 95, description: Percentile of the peak frames' distance to neutral taken as an actor's expression range per shape (normalise range).}
      range_floor: {type: number, exclusiveMinimum: 0, default: 0.05, description: "Smallest expression range of a shape (coefficient units): a shape an actor barely moves is not blown up to the scale of the others."}
      covariance: {type: string, enum: [diag, full, spherical], default: diag, description: "Covariance type of the class models' Gaussians (model_choice fixed; the paper's models are diagonal)."}
      model_choice:
        type: object
        additionalProperties: false
        default: {}
        description: "How the class models' size (states, mixture components, covariance type) is chosen: fixed (n_states, n_mix, covariance above; the paper's 5 x 20) or by cross-validation over the model set's IE takes (results/models/<set>/model_choice.csv)."
        properties:
          mode: {type: string, enum: [fixed, cv], default: cv, description: "fixed: n_states x n_mix, covariance (the paper: 5 x 20, diag). cv: every candidate of the grid below is trained on part of the IE takes (whole takes held out when each emotion has two or more, else contiguous blocks of every take) and scored on the rest; the best one trains the final models."}
          states: {type: array, items: {type: integer, minimum: 1}, minItems: 1, default: [3, 5], description: Hidden states per class model tried (mode cv).}
          mixtures: {type: array, items: {type: integer, minimum: 1}, minItems: 1, default: [1, 2, 4], description: Mixture components per state tried (mode cv).}
          covariance: {type: array, items: {type: string, enum: [diag, full, spherical]}, minItems: 1, default: [diag, full], description: Covariance types tried (mode cv).}
          criterion: {type: string, enum: [accuracy, loglik], default: accuracy, description: "What the held-out IE frames judge: the composite's frame accuracy against their manual labels (else their segmentation), or the class models' log-likelihood per frame of their own phase runs."}
          folds: {type: integer, minimum: 2, default: 2, description: Cross-validation folds (at most the number of IE takes of the rarest emotion when whole takes are held out).}
          frame_step: {type: integer, minimum: 1, default: 8, description: "Every n-th frame trains and is scored inside the cross-validation (coarser than train.frame_step, for time)."}
          n_iter: {type: integer, minimum: 1, default: 10, description: EM iterations per class model inside the cross-validation (one seed).}
  composite:
    type: object
    additionalProperties: false
    default: {}
    description: Composite HMM (eqs. 7-9).
    properties:
      prob_out: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.01, description: Probability per frame of leaving a class.}
      decoding: {type: string, enum: [duration, paper], default: duration, description: "How both annotators turn frame evidence into labels. duration: explicit label durations learned from the IE segmentation (a label run lasts at least min_duration_fraction of its short IE runs, then a geometric tail with the IE mean length). paper: the composite's Viterbi path (eqs. 7-9, probOut) and the discriminative annotator's sticky Viterbi."}
      min_duration_fraction: {type: number, minimum: 0, maximum: 1, default: 0.5, description: "Minimum duration of a label run, as a fraction of the 10th percentile of that label's run lengths in the IE segmentation (peak runs for an emotion, neutral runs for neutral)."}
  annotate:
    type: object
    additionalProperties: false
    default: {}
    description: Frame labelling.
    properties:
      enabled:
        enum: [auto, true, false]
        default: auto
        description: "Label the frames with emotions (segment, train, composite, annotate, evaluate, ELAN files). auto: when at least one IE take has a manual annotation; every emotion then needs an annotated IE take and at least one SE take must be annotated (to score). false: a synthesis-only corpus (coefficients, glTF/CSV, quality, report; label columns empty)."
      review_confidence: {type: number, minimum: 0, maximum: 1, default: 0.6, description: "Spans whose confidence falls below this are marked for review in ELAN, when the models have no review calibration (annotate without --calibration)."}
      review_fraction: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.15, description: "The review tier (ELAN review spans, evaluation): frames whose review confidence (the calibrated posterior and the distance to the nearest predicted boundary, in a logistic model fitted on held-out IE takes by the calibrate stage) falls below a threshold chosen on those takes to flag at most this fraction of their frames; in every annotated take at most this fraction of its frames is flagged (the lowest review confidences)."}
  evaluation:
    type: object
    additionalProperties: false
    default: {}
    description: "How the annotators are scored on actors the models never saw (the held-out protocol of reports/metrics.json, key leave_one_actor_out)."
    properties:
      actor_folds: {type: integer, minimum: 2, default: 5, description: "Folds over actors: every actor with an annotated SE take is held out exactly once, its labels coming from models trained without it. With this many such actors or fewer, one model set per actor (leave-one-actor-out, loao-<actor>); with more, they are dealt in sorted order into this many sets (fold1, fold2, ...), so a corpus trains at most actor_folds + 1 model sets (the pooled set included) however many actors it has."}
  elan:
    type: object
    additionalProperties: false
    default: {}
    description: The ELAN review files (results/elan/<actor>/<take>.eaf).
    properties:
      preview:
        type: object
        additionalProperties: false
        default: {}
        description: "A preview video per take (results/preview/<actor>/<take>.mp4, H.264): the avatar rendered from the solved coefficients, frame i at i/fps from the take's start (the .eaf's time origin), linked as each .eaf's media (the capture then a linked secondary file). Off by default to keep the demo build's time; a 10 s take renders in about a second or two."
        properties:
          enabled: {type: boolean, default: false, description: "Render the preview videos and link them in the .eaf files."}
          fps: {type: number, exclusiveMinimum: 0, maximum: 120, default: 25, description: Frames per second of the preview videos (the coefficients are interpolated between capture frames).}
          size: {type: integer, minimum: 16, maximum: 2160, multipleOf: 2, default: 480, description: "Height of the preview videos in pixels (even, for H.264 yuv420p); the width follows the face's proportions."}
  models_from:
    type: [string, "null"]
    default: null
    description: "Label this study's takes with models trained in another study instead of training here: a model set folder (<other study>/results/models/pooled), the corpus folder of a built study (<other study>/results/corpus) or the study folder. No train job runs and no annotated take is needed; each actor is normalised from its own IE takes (segmented without labels); the labels are scored when an SE take is annotated, else the report says they are unscored. The config's emotions must be the models' and the takes at their frame rate ('lsfcorpus check-study' checks both). null: train on this study's annotated IE takes."
