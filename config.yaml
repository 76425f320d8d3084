# DynaWM configuration: every hyperparameter, with units and paper references.
# Override any value from the CLI: python train.py --set env.rewards.scales.orientation=-5.0
# Unknown keys are errors.

env:
  sim:
    dt: 0.005                 # s, physics step: 200 Hz (paper §IV)
    decimation: 4             # physics steps per policy step: 50 Hz policy (paper §IV)
    nthread: 0                # mujoco.batch threads; 0 = all cores
    wheel_shape: sphere       # sphere | cylinder: wheel collision shape; sphere is 1.3x faster on a height field (docs/benchmarks.md)
  episode_length_s: 20.0      # s
  control:
    default_joint_pos: [0.0, -0.5, 1.0, 0.0, 0.0, -0.5, 1.0, 0.0]   # rad, order abad hip knee wheel (L, R)
    leg_action_scale: 0.25    # rad of leg position target per unit action (TRON1)
    wheel_action_scale: 10.0  # rad/s of wheel velocity target per unit action (0.8 m/s = 6.3 rad/s)
    kp_leg: 40.0              # N m / rad (TRON1: 40-42)
    kd_leg: 2.5               # N m s / rad (TRON1)
    kd_wheel: 0.8             # N m s / rad, wheels are velocity-controlled, kp 0 (TRON1)
    torque_limit_leg: 80.0    # N m (TRON1)
    torque_limit_wheel: 40.0  # N m (TRON1)
    clip_actions: 10.0        # actions are clipped to +-this before scaling
  commands:
    resample_time_s: 10.0     # s between command resamples
    lin_vel_x: [-0.6, 0.8]    # m/s (Table IV v_xy; v_y is fixed at 0: a wheeled biped cannot strafe)
    ang_vel_z: [-0.3, 0.3]    # rad/s (Table IV); in heading mode the clip of the heading controller
    heading_command: true     # steer toward a sampled heading: ω_z = clip(heading_gain · heading error, ang_vel_z)
                              # (legged_gym); false draws ω_z from ang_vel_z. docs/choices.md
    heading: [-3.14159, 3.14159]   # rad, world-frame target heading, drawn at every resample
    heading_gain: 0.5         # 1/s, ω_z command per rad of heading error (legged_gym)
  init:
    xy_offset: 0.5            # m, spawn uniformly within +-this of the tile origin
    yaw: [-3.14159, 3.14159]  # rad, spawn heading
    height_margin: 0.03       # m, spawn this far above the terrain (a fallen start: its lowest point)
    fallen_prob: 0.25         # §IV-A: share of resets that start lying down in one of fallen_states (the paper gives
                              # none; docs/choices.md#fallen-starts); 0 = every robot starts upright
    fallen_states: [front, back, left, right]   # §IV-A "front, down, or lying on either side" (docs/choices.md);
                              # upside_down (wheels up) may be added, not in the paper
    fallen_offset: 0.3        # rad, uniform +- perturbation of a fallen start's roll and pitch (§IV-A's "pose offset")
    fallen_on_lanes: true     # false (not in the paper): in terrain.mode stairs only the flat field's robots start lying
  terrain:
    mode: curriculum          # curriculum (training grid) | flat | stairs (evaluation lanes)
    horizontal_scale: 0.1     # m between height samples; a riser becomes a ramp this wide (legged_gym: 0.1). docs/choices.md
    tile_size: 8.0            # m, one tile per (level, type) (legged_gym)
    border: 5.0               # m of flat ground around the grid
    num_levels: 10            # rows of difficulty
    types: [flat, slope, stairs_up, stairs_up, stairs_down, discrete, rough]   # columns (§IV-A's five types;
                              # stairs up and down); a type listed twice gets twice the robots: 2/7 climb stairs
    platform_size: 2.0        # m, flat spawn platform at each tile centre
    max_slope_deg: 30.0       # deg at the top level (§IV-A: slopes <= 30 deg)
    step_height: [0.02, 0.18] # m, riser at the lowest and the top level (§IV-A: <= 0.18 m; docs/choices.md)
    step_tread: 0.30          # m (a multiple of horizontal_scale keeps treads exact)
    stairs_geometry: heightfield   # stairs tiles collide with the height field: risers are ramps horizontal_scale
                              # wide, which wheels roll up | boxes: vertical risers, as real stairs (docs/choices.md)
    max_discrete_height: 0.16 # m at the top level (§IV-A: <= 0.16 m)
    discrete_num_blocks: 40   # blocks per tile
    discrete_block_size: [0.4, 1.2]   # m, block side length range
    max_rough: 0.03           # m, uniform noise at the top level (§IV-A: <= 0.03 m)
    curriculum: true          # move robots between levels by distance covered
    init_max_level: 4         # robots start on levels 0..this
    stairs:                   # mode: stairs (evaluation); robot i runs on lane i % len(lanes)
      horizontal_scale: 0.01  # m, spacing of the height map for scans and labels (and collision with heightfield)
      geometry: boxes         # boxes: MuJoCo collides with exact box steps | heightfield: with the height map,
                              # risers as ramps as in training (use horizontal_scale 0.1 for the training spacing)
      lane_width: 2.0         # m
      border: 2.0             # m
      run_up: 2.0             # m of flat ground before the first riser
      start_x: 0.5            # m, spawn x on the run-up
      landing: 3.0            # m of flat top landing after the last step
      lanes:
        - {tread: 0.32, riser: 0.12, num_steps: 10, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0}
      # not in the paper (training lanes of the stairs schedule; evaluate.py resets them to these defaults):
      lane_lin_vel_x: null    # m/s [lo, hi] commanded on the lanes; null = env.commands.lin_vel_x
      lane_heading: null      # rad [lo, hi] commanded on the lanes; null = env.commands.heading
      flat_field_columns: 0   # extra columns (robot i on column i % (lanes + this)) spawned on a flat square
                              # beside the lanes, at a random yaw, under env.commands: flat driving kept alongside
      flat_field_size: 20.0   # m, side of that square
  observation:
    history_len: 5            # H: student input o_{t:t-H} (CTS re-implementations 5, TRON1 10)
    scales: {ang_vel: 0.25, joint_vel: 0.05, lin_vel: 2.0, lin_vel_cmd: 2.0, ang_vel_cmd: 0.25, contact_force: 0.01}
    height_scan: {x: [-0.8, 0.8], y: [-0.5, 0.5], nx: 17, ny: 11}   # m, yaw-aligned grid (legged_gym)
    noise:
      enabled: true
      level: 1.0              # multiplies every noise amplitude below
      ang_vel: 0.2            # rad/s, uniform half-width
      gravity: 0.05           # projected gravity units
      joint_pos: 0.01         # rad
      joint_vel: 1.5          # rad/s
  randomization:              # Table IV; drawn afresh at every reset of a robot
    enabled: true
    added_base_mass: [-0.1, 1.2]   # kg
    com_x: [-0.02, 0.02]      # m, base CoM offset
    com_y: [-0.01, 0.01]      # m
    com_z: [-0.02, 0.02]      # m
    friction: [0.1, 1.7]      # coefficient
    restitution: [0.3, 1.0]   # coefficient of restitution, mapped to MuJoCo's contact damping ratio
    kp_factor: [0.95, 1.05]   # x kp
    kd_factor: [0.98, 1.02]   # x kd
    motor_strength: [0.85, 1.05]   # x PD torque
    init_joint_factor: [0.5, 1.5]  # x default joint angle at reset
    nominal_friction: 1.0     # used when randomization is off
    nominal_restitution: 0.0  # used when randomization is off (critically damped contact)
  rewards:                    # Table III; each term is weight x value x dt (dt = 0.02 s policy step)
    tracking_coef: 8.3        # 1/(m/s)^2 in exp(-8.3 ||v - v_cmd||^2)
    upright_gate: none        # not in the paper (none): tracking | all (every term but orientation) paid x max(0, -g_z),
                              # nothing to a robot lying down (lying otherwise pays: docs/experiments.md#lying-pays)
    orientation_past_horizontal: false   # not in the paper (false = Table III's ||g_xy||): upside down (g_z > 0) the
                              # orientation term is 2 - ||g_xy||, so it grows to 180 deg instead of falling past 90
    feet_distance_target: 0.28   # m
    hip_rate_threshold: 0.05  # rad
    air_time_min: 0.15        # s, stairs_air_time pays flight beyond this per touchdown
    air_time_max: 0.5         # s, ... and up to this
    clearance_max: 0.2        # m, stairs_clearance counts a lifted wheel's height up to this (top riser 0.18)
    stepping_aids_where: stairs_up   # stairs_up (tiles; every lane in stairs mode) | everywhere (every tile: docs/experiments.md)
    hop_ref_zones: [0.2, 0.1, 0.04]   # m of riser_distance (wheel front to the riser ahead) where the reference hop's
                              # crouch, extension and tuck begin; the tuck lasts until the wheel's centre is over the riser
    hop_ref_knee: [1.6, 0.6, 2.2]     # rad, knee reference of the three zones (default pose 1.0)
    hop_ref_lean: [0.0, 0.0, 0.0]     # rad added to the hips' -knee / 2 in the three zones (env.hop_ref_actions)
    hop_ref_wheel: []         # wheel actions of the three phases (x wheel_action_scale rad/s; null: the policy's in that
                              # phase); []: the policy's wheels throughout (hop_probe.py searches them)
    hop_ref_sigma: 0.3        # rad, width of stairs_hop_ref's exp(-(q_knee - q_ref)^2 / sigma^2)
    hop_ref_lookahead: 0.2    # m past a wheel's front searched for a riser
    hop_ref_min_rise: 0.03    # m, a terrain rise this high above the ground under the wheel counts as a riser
    hop_ref_cue: distance     # what starts the reference hop: distance (the zones above, read from the terrain ahead)
                              # | contact (the leading wheel touching the riser, an event the student senses;
                              # the phases then run on time: hop_ref_times)
    hop_ref_touch: 0.015      # m of riser_distance at which a wheel touches the riser (contact cue): at contact it
                              # reads 0.003-0.013 (1 cm samples of a 1 cm height map), 2 cm before it 0.023
    hop_ref_times: [0.1, 0.25]   # s after the touch where the extension and the tuck begin (the crouch before them);
                              # the tuck lasts until both wheels have landed on the tread (or 1 s)
    hop_ref_brake_s: 0.0      # s after a contact hop's landing that the wheels brake (hop_ref_brake_wheel); 0 = none
    hop_ref_brake_wheel: 0.0  # wheel action while braking (x wheel_action_scale rad/s); the legs stay the policy's
    standup_track_ref: standup_refs.json   # the motions standup_track follows (standup_probe.py --save)
    standup_track_sigma: 0.5  # rad, width of standup_track's exp(-mean_legs (q - q_ref)^2 / sigma^2)
    scales:
      tracking_lin_vel: 7.0
      tracking_ang_vel: 4.0
      orientation: -10.0
      torques: -1.0e-6
      dof_acc: -2.5e-6
      action_rate: -0.12
      action_smoothness: -0.005
      feet_distance: -0.01
      no_fly: -0.4
      joint_pos_bias: -1.2
      leg_pos_bias: -0.8
      hip_rate: 0.1
      stairs_air_time: 0.0    # stepping aid on stairs-up tiles, not in Table III: 0 = the paper (docs/choices.md)
      stairs_clearance: 0.0   # stepping aid on stairs-up tiles, not in Table III: 0 = the paper (docs/choices.md)
      stairs_hop_ref: 0.0     # stepping aid on stairs-up tiles, not in Table III: 0 = the paper (docs/choices.md)
      stairs_climb: 0.0       # stepping aid on stairs-up tiles, not in Table III: 0 = the paper; per metre of new height
      stall: 0.0              # x dt = reward per stall termination (termination.stall_time_s); not in Table III
      standup_track: 0.0      # tracking of the reference stand-up while it plays (lying starts), not in Table III: 0 = the paper
  termination:
    contact_bodies: [base, abad_L, abad_R]   # contact here ends the episode. Not thigh/shank: the shank
                              # touches the nosing on every climb of a riser above ~12 cm (docs/choices.md)
    contact_force: 1.0        # N
    max_tilt: 0.8             # |g_xy| of projected gravity (0.8 = 53 deg)
    down_time_s: 5.0          # s a robot may stay down (contact above or tilt) before its episode ends: a fall is
                              # recoverable, as the paper's fallen starts need; 0 = a fall ends it at once (docs/choices.md)
    max_qvel: 1000.0          # rad/s or m/s; above this the simulation counts as unstable
    stall_time_s: 0.0         # s; > 0 ends the episode of a robot told to drive whose base moved under
                              # stall_distance in this long. Not in the paper (0 = off): stairs practice (docs/experiments.md)
    stall_distance: 0.2       # m

algorithm:
  # Variant (§IV-B). train.py --method/--wm/--mt set these; cts/rma/robust need world_model off, momentum_target false.
  method: dynawm              # dynawm | cts | rma (teacher only) | robust (no privileged input)
  world_model: res            # res (eq. 6, Dense-LayerNorm-Swish) | resnet (Res-WM) | mlp (MLP-WM) | off (w/o WM)
  momentum_target: true       # BYOL momentum target encoder (§III-B); false = CTS direct MSE (w/o MT)
  world_model_sees_action: true  # W_ω(zᵗ, s, a_t) instead of eq. 4's W_ω(zᵗ, s): s_{t+1} depends on a_t (notes)
  student_every: 4            # the first ceil(N / 4) robots are students: 3 teachers : 1 student (§IV, 3000/1000)
  num_steps: 24               # control steps per robot per iteration (CTS / rsl_rl)
  gamma: 0.99                 # discount γ (eq. 1)
  gae_lambda: 0.95            # GAE λ (not the L_mse weight)
  clip_eps: 0.2               # PPO clip ε (eq. 2)
  entropy_coef: 0.01          # entropy bonus on the PPO step (CTS)
  max_grad_norm: 1.0          # gradient-norm clip of every step
  num_epochs: 3               # Alg. 1 first inner loop: epochs of WM + PPO + value steps (CTS: 5; 3 keeps the
                              # CPU update near the collection time, docs/benchmarks.md)
  num_minibatches: 4          # minibatches per epoch (each holds 1/M of the teacher and 1/M of the student rows)
  lr_ppo: 1.0e-3              # α_ppo (Alg. 1): PPO and value steps
  desired_kl: 0.01            # adaptive α_ppo on the minibatch KL (CTS/rsl_rl); null = fixed α_ppo
  lr_wm: 1.0e-3               # α_wm (Alg. 1): world model + teacher encoder step on L_pred (eq. 5)
  lr_student: 1.0e-3          # β (Alg. 1): student encoder + predictor step
  student_epochs: 3           # Alg. 1 second inner loop, over the student samples D^s (paper profile: 5)
  student_minibatches: 4      # minibatches per student epoch
  tau: 0.99                   # τ of the momentum target EMA (eq. 7), paper range [0.9, 0.99]
  lambda_mse: 1.0             # λ, weight of L_mse (eq. 9) in L_moment + λ·L_mse (paper gives no value)
  lambda_action: 0.0          # not in the paper (0 = the paper): weight of L_act, the gap between the actor's means on
                              # zˢ and on zᵗ over the students' own rows (the teacher's actions as targets, DAgger-
                              # like), added to the student step; gradients reach θˢ only (docs/choices.md)
  lambda_roa: 0.0             # not in the paper (0 = the paper): weight of L_roa = ‖zᵗ − sg(zˢ)‖² over the teachers'
                              # rows, added to the PPO step: θᵗ is pulled toward the student's estimate (regularized
                              # online adaptation, Fu et al. 2022), so the actor acts on what a blind history can tell
  hop_bc_coef: 0.0            # not in the paper (0 = the paper): weight of L_hop_bc, the mean squared gap between the
                              # actor's mean leg actions and the reference hop's (env.hop_ref_actions) on the teachers'
                              # stairs-up rows, a step of its own optimizer after each PPO step (docs/choices.md)
  lr_hop_bc: 1.0e-4           # fixed rate of that step (not the KL schedule of α_ppo)
  hop_bc_anchor: 0.0          # not in the paper (0 = off): weight of L_hop_anchor in that step, which holds every action
                              # the reference does not set at the rollout's mean (stair_aids.hop_anchor_loss), so that
                              # the imitation changes the hop only
  hop_bc_actor_only: false    # not in the paper: that step trains the actor θ (and std) alone, not the teacher encoder θᵗ
  hop_mix: 0.0                # not in the paper (0 = the paper): β_mix, where the reference hop is defined a robot
                              # executes (1 - β_mix)·a + β_mix·a_ref (stair_aids.hop_mix_weight; docs/choices.md)
  hop_mix_iterations: [0, 0]  # absolute iterations: β_mix = hop_mix up to the first, linearly 0 at the second
  hop_mix_gate: 0.0           # not in the paper (0 = no gate): the anneal advances only while the running climb is at
                              # least this fraction of its best since the anneal began (stair_aids.HopMixAnneal)
  standup_mix: 0.0            # not in the paper (0 = the paper): β of the reference stand-up's action mix: a robot whose
                              # episode started lying executes (1 - β)·a + β·a_ref while its state's motion plays
                              # (standup_ref.py; docs/choices.md#reference-standup)
  standup_mix_iterations: [0, 0]   # absolute iterations: β = standup_mix up to the first, linearly 0 at the second
  standup_mix_gate: 0.0       # not in the paper (0 = no gate): as hop_mix_gate, on the running fallen_stood_up
  standup_ref: standup_refs.json   # the motions, one per lying state (python standup_probe.py --save FILE); relative
                              # to this folder
  standup_bc_coef: 0.0        # not in the paper (0 = off): weight of L_standup_bc, the mean squared gap between the
                              # actor's mean and the playing reference stand-up on the teachers' rows, a term of the
                              # PPO step's loss (stair_aids.HopAids.standup_term)
  standup_blend_s: 0.0        # s over which each keyframe of the reference stand-up is reached linearly from the one
                              # before (0 = steps, the probe's motion)
  standup_std_scale: 1.0      # not in the paper (1 = off): a robot that is down samples with sigma x this, and PPO's
                              # log-probabilities follow (stair_aids.HopAids.row_log_std)
  standup_noise_hold_s: 0.0   # not in the paper (0 = i.i.d. per step): s a robot that is down holds its exploration
                              # noise before a new draw (stair_aids.HopAids.exploration_noise)
  standup_aid_tilt: 0.0       # |g_xy| (or upside down) above which a down robot gets standup_std_scale, standup_noise_hold_s and counts
                              # as down for standup_sil_coef (0 = every robot that is down, env.termination's rule)
  standup_sil_coef: 0.0       # not in the paper (0 = off): weight of L_sil, the mean squared gap between the actor's
                              # mean and the actions sampled in segments that got a robot from down to upright, a
                              # term of the PPO step's loss (standup_sil.py; stair_aids.HopAids.self_imitation_loss)
  standup_sil_window_s: 3.0   # s: a segment keeps its last this many seconds before the robot got upright
  standup_sil_max_s: 0.0      # s: a segment whose robot took longer from its first step down to upright is dropped
                              # (0 = none is dropped)
  standup_sil_fastest: 1.0    # share of each lying kind's stand-ups kept, the fastest of its last 256 (1 = all;
                              # stair_aids.lying_kind: front, back, either side, upside down)
  standup_sil_capacity: 20000 # rows of the self-imitation memory (first in, first out)
  standup_sil_batch: 1024     # memory rows drawn for each PPO minibatch's L_sil
  standup_bc_tilt: 0.0        # |g_xy| (or upside down) above which a lying teacher's row is imitated (0 = wherever the reference plays;
                              # the motions' last keyframes are poses passed through near upright, not stances)

policy:
  # Sizes: the paper gives none; CTS re-implementations use [512, 256] encoders, 32-d latent, [512, 256, 128]
  # actor/critic (profile `paper` below). The CPU default is smaller, chosen from docs/benchmarks.md.
  activation: relu            # encoders, actor, critic, predictor. CTS uses elu (profile `paper`); relu is
                              # 10% faster on CPU, where elu's exp is the largest non-matmul cost (bench_train.md)
  latent_dim: 32              # size of zᵗ, zˢ (CTS)
  normalize_latent: true      # L2-normalize zᵗ and zˢ; not in the paper (CTS re-implementations)
  teacher_encoder: [128, 64]  # E_θᵗ hidden widths, s_t -> zᵗ
  student_encoder: [128, 64]  # E_θˢ hidden widths, o_{t:t-H} (flattened) -> zˢ; E_θ̂ˢ is a copy
  student_encoder_type: mlp   # mlp: the layers above on the flattened history | tcn: per-step Dense, then 1-D
                              # convolutions over time (RMA's adaptation module; for long histories, docs/choices.md)
  tcn: {embed: 32, layers: [[32, 8, 4], [32, 5, 1], [32, 5, 1]]}   # tcn: embedding width; (channels, kernel, stride)
                              # per convolution, RMA's for H = 50 (at least 26 steps)
  actor: [128, 64, 32]        # hidden widths of the actor on [z, o_t]
  critic: [128, 64, 32]       # hidden widths of the privileged critic on s_t
  predictor: [64]             # q_ξ hidden widths, zˢ -> latent (BYOL predictor)
  init_std: 1.0               # initial action std (CTS)
  standup_actor_tilt: 0.0     # not in the paper (0 = off, the paper's one actor): a second actor drives a robot whose
                              # |g_xy| in o_t is above this or who is upside down (getting up); a resume may add it as a copy of the actor
  obs_clip: 5.0               # normalized observations are clipped to +-this
  world_model:
    width: 128                # width of h_i in eq. 6 (and of the resnet / mlp variants)
    num_blocks: 2             # residual blocks (res, resnet); mlp is always 4 Dense layers

runner:
  num_envs: 1024              # robots; the paper trains 4000 on a GPU (profile `paper`)
  schedule: stairs            # --schedule NAME: the stage list schedules.NAME below (null: one stage to iterations)
  iterations: null            # total iterations (--iterations); null = the schedule's last `until`. A number ends
                              # the schedule there or runs its last stage on; --resume continues up to it
  max_wall_min: null          # min of training wall time, summed over resumes (--max-minutes); when reached the
                              # run saves last.pt and final.pt and stops, as at runner.iterations. null = no limit
  seed: 0                     # torch + env seed (--seed)
  device: auto                # auto = cuda if available, else cpu (--device)
  torch_threads: 0            # torch intra-op threads; 0 = torch's default (all cores). 1 on a busy machine
  run_root: runs              # run folders runs/<YYYYmmdd-HHMMSS>-<variant>/ (--run-dir sets one explicitly)
  save_interval: 50           # iterations between checkpoints (the last one is always saved)
  pc_corr_interval: 25        # iterations between student/teacher PC-correlation logs (needs evaluate.py)
  pc_corr_samples: 4096       # rollout samples used for the PC-correlation
  check_interval: 250         # iterations between in-training checks of teacher and student (checks.py: 12 / 16 cm box
                              # stairs on 26 / 32 cm treads, flat ground under Table IV's commands, stand-up from
                              # the four lying states); 0 = none
  profiles:                   # --profile NAME applies NAME's overrides before --set
    paper:                    # the paper's setting (§IV): 4000 envs, 3000 teachers / 1000 students, CTS sizes
      - runner.num_envs=4000
      - algorithm.student_every=4
      - algorithm.tau=0.99
      - algorithm.lambda_mse=1.0
      - policy.teacher_encoder=[512, 256]
      - policy.student_encoder=[512, 256]
      - policy.actor=[512, 256, 128]
      - policy.critic=[512, 256, 128]
      - policy.world_model.width=512
      - policy.activation=elu
      - algorithm.num_epochs=5
      - algorithm.student_epochs=5

# Training schedules (train.py --schedule NAME; runner.schedule is the default). A stage runs the iterations
# (previous until, until]; at its start its `set` overrides (--set syntax, cumulative over the stages, the run's own
# --set on top) apply, and the env is rebuilt from the new config: new_env true resets every robot (a terrain
# change), false carries the robots over. Networks, optimizers, normalizers and the iteration count go on.
# Only the first stage may set runner.*, policy.*, env.observation.* or the method keys (a later stage may add the
# stand-up actor, policy.standup_actor_tilt from 0: docs/choices.md#standup-actor).
schedules:
  paper:                      # the paper's setup alone (§IV-A curriculum, Table III rewards, no stair aids)
    - {name: curriculum, until: 1500, new_env: false, set: []}
  flat:                       # flat ground only, 512 robots: balance and velocity tracking (docs/experiments.md)
    - {name: flat, until: 700, new_env: false, set: [env.terrain.mode=flat, runner.num_envs=512]}
  stairs:                     # the default, aimed at one policy for Table II's box stairs and flat ground (its student
                              # does not climb well yet: README "Results"). Stages after `walk` are not in the paper
                              # (README "Train", docs/experiments.md#try-7)
    - name: walk              # the paper's curriculum on the height-field grid: gait, balance, command tracking
      until: 400
      new_env: false
      set:                    # upright starts, a fall ends the episode, as checkpoints/dynawm.pt trained: §IV-A's
        - env.init.fallen_prob=0.0          # fallen starts delayed balancing from scratch, and no run learned
        - env.termination.down_time_s=0.0   # to get up (docs/experiments.md#getting-up)
    - name: ride              # every robot on box-stair lanes, where it executes the reference hop (action mix
      until: 1200             # β_mix = 1, algorithm.hop_mix) and is paid for the metres it climbs
      new_env: true
      set:
        - env.terrain.mode=stairs
        - &stairs_lanes >-
          env.terrain.stairs.lanes=[
          {tread: 0.32, riser: 0.06, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0},
          {tread: 0.32, riser: 0.08, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0},
          {tread: 0.32, riser: 0.10, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0},
          {tread: 0.32, riser: 0.12, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0},
          {tread: 0.32, riser: 0.14, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0},
          {tread: 0.32, riser: 0.16, num_steps: 8, riser_noise: 0.0, tread_noise: 0.0, lip: 0.0}]
        - env.terrain.stairs.landing=6.0
        - env.terrain.stairs.lane_lin_vel_x=[0.3, 0.6]    # m/s, forward up the lanes
        - env.terrain.stairs.lane_heading=[0.0, 0.0]      # rad, facing the stairs
        - env.terrain.stairs.flat_field_columns=0         # no flat field until `field` (the student climbs more)
        - env.terrain.stairs.flat_field_size=16.0         # m
        - env.episode_length_s=12.0
        - env.rewards.hop_ref_knee=[1.6, 0.6, 2.7]        # rad: crouch, extend, tuck
        - env.rewards.hop_ref_lean=[0.0, 0.0, 0.5]        # rad: the tuck leans the hips forward
        - env.rewards.scales.stairs_hop_ref=10.0
        - env.rewards.scales.stairs_climb=100.0           # per metre of new height under both wheels
        - env.termination.stall_time_s=3.0                # s: standing before a riser ends the episode ...
        - env.rewards.scales.stall=-1500.0                # ... at the cost of a fall
        - algorithm.hop_mix=1.0
        - algorithm.hop_mix_iterations=[1200, 1500]       # β_mix 1 to iteration 1200, then linearly 0 at 1500 ...
    - name: anneal            # ... held while the running stairs_climbed is below 0.9 of its best since 1200, so
      until: 1700             # the policy takes the hop over at its pace (it goes on into `climb` if not yet 0)
      new_env: false
      set: [algorithm.hop_mix_gate=0.9]
    - name: climb             # the same lanes without the mix: the blind student learns the hop after the teacher
      until: 2300
      new_env: false
      set: []
    - name: field             # 6 of 12 columns drive Table IV's full commands on a flat field beside the lanes
      until: 2650
      new_env: true
      set: [env.terrain.stairs.flat_field_columns=6]
  stairs-hop:                 # the hand-staged recipe of checkpoints/dynawm-hop.pt (to 3100) and its field stage
                              # (dynawm-hop-field.pt, to 3700) as one schedule; not in the paper after `walk`
                              # (docs/experiments.md#action-mix, #anneal, #student, #flat-and-hop)
    - {name: walk, until: 600, new_env: false,    # upright starts, a fall ends the episode, as these were trained
       set: [env.init.fallen_prob=0.0, env.termination.down_time_s=0.0]}
    - name: mix               # the curriculum grid with box stairs tiles, every robot under the full action mix
      until: 1100
      new_env: true
      set:
        - env.terrain.stairs_geometry=boxes
        - env.rewards.hop_ref_knee=[1.6, 0.6, 2.7]        # rad: crouch, extend, tuck
        - env.rewards.hop_ref_lean=[0.0, 0.0, 0.5]        # rad
        - env.rewards.scales.stairs_hop_ref=10.0
        - env.termination.stall_time_s=3.0                # s
        - env.rewards.scales.stall=-1500.0
        - algorithm.hop_mix=1.0
        - algorithm.hop_mix_iterations=[1350, 1850]       # β_mix 1 to iteration 1350, then linearly 0 at 1850
    - name: practice          # every robot on the 6-16 cm lanes, driving forward, paid for the climb
      until: 1350
      new_env: true
      set:
        - env.terrain.mode=stairs
        - *stairs_lanes
        - env.terrain.stairs.landing=6.0
        - env.commands.lin_vel_x=[0.3, 0.6]               # m/s
        - env.commands.heading=[0.0, 0.0]                 # rad
        - env.episode_length_s=12.0
        - env.rewards.scales.stairs_climb=100.0           # per metre
    - {name: anneal, until: 1850, new_env: false, set: []}
    - {name: climb, until: 3100, new_env: false, set: []}
    - name: field             # 6 of 12 columns drive Table IV's full commands on a flat field beside the lanes
      until: 3700
      new_env: true
      set:
        - env.commands.lin_vel_x=[-0.6, 0.8]              # m/s
        - env.commands.heading=[-3.14159, 3.14159]        # rad
        - env.terrain.stairs.lane_lin_vel_x=[0.3, 0.6]    # m/s, the lanes keep the practice commands
        - env.terrain.stairs.lane_heading=[0.0, 0.0]      # rad
        - env.terrain.stairs.flat_field_columns=6
        - env.terrain.stairs.flat_field_size=16.0         # m
