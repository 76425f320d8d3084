# DynaWM configuration: every hyperparameter, with units and paper references.
# Override any value from the CLI: python train.py --set env.rewards.scales.orientation=-5.0
# Unknown keys are errors.

env:
  # (filled in by env.py author)

algorithm:
  # Variant (§IV-B). train.py --method/--wm/--mt set these; cts/rma/robust need world_model off, momentum_target false.
  method: dynawm              # dynawm | cts | rma (teacher only) | robust (no privileged input)
  world_model: res            # res (eq. 6, Dense-LayerNorm-Swish) | resnet (Res-WM) | mlp (MLP-WM) | off (w/o WM)
  momentum_target: true       # BYOL momentum target encoder (§III-B); false = CTS direct MSE (w/o MT)
  world_model_sees_action: true  # W_ω(zᵗ, s, a_t) instead of eq. 4's W_ω(zᵗ, s): s_{t+1} depends on a_t (notes)
  student_every: 4            # robot i is a student if i % 4 == 0: 3 teachers : 1 student (§IV, 3000/1000)
  num_steps: 24               # control steps per robot per iteration (CTS / rsl_rl)
  gamma: 0.99                 # discount γ (eq. 1)
  gae_lambda: 0.95            # GAE λ (not the L_mse weight)
  clip_eps: 0.2               # PPO clip ε (eq. 2)
  entropy_coef: 0.01          # entropy bonus on the PPO step (CTS)
  max_grad_norm: 1.0          # gradient-norm clip of every step
  num_epochs: 5               # Alg. 1 first inner loop: epochs of WM + PPO + value steps
  num_minibatches: 4          # minibatches per epoch (each holds 1/M of the teacher and 1/M of the student rows)
  lr_ppo: 1.0e-3              # α_ppo (Alg. 1): PPO and value steps
  desired_kl: 0.01            # adaptive α_ppo on the minibatch KL (CTS/rsl_rl); null = fixed α_ppo
  lr_wm: 1.0e-3               # α_wm (Alg. 1): world model + teacher encoder step on L_pred (eq. 5)
  lr_student: 1.0e-3          # β (Alg. 1): student encoder + predictor step
  student_epochs: 5           # Alg. 1 second inner loop, over the student samples D^s
  student_minibatches: 4      # minibatches per student epoch
  tau: 0.99                   # τ of the momentum target EMA (eq. 8), paper range [0.9, 0.99]
  lambda_mse: 1.0             # λ, weight of L_mse (eq. 10) in L_moment + λ·L_mse (paper gives no value)

policy:
  # Sizes: the paper gives none; CTS re-implementations use [512, 256] encoders, 32-d latent, [512, 256, 128]
  # actor/critic (profile `paper` below). The CPU default is smaller, chosen from notes/bench_train.md.
  activation: elu             # encoders, actor, critic, predictor (CTS)
  latent_dim: 32              # size of zᵗ, zˢ (CTS)
  normalize_latent: true      # L2-normalize zᵗ and zˢ (CTS re-implementations)
  teacher_encoder: [128, 64]  # E_θᵗ hidden widths, s_t -> zᵗ
  student_encoder: [128, 64]  # E_θˢ hidden widths, o_{t:t-H} (flattened) -> zˢ; E_θ̂ˢ is a copy
  actor: [128, 64, 32]        # hidden widths of the actor on [z, o_t]
  critic: [128, 64, 32]       # hidden widths of the privileged critic on s_t
  predictor: [64]             # q_ξ hidden widths, zˢ -> latent (BYOL predictor)
  init_std: 1.0               # initial action std (CTS)
  obs_clip: 5.0               # normalized observations are clipped to +-this
  world_model:
    width: 128                # width of h_i in eq. 6 (and of the resnet / mlp variants)
    num_blocks: 2             # residual blocks (res, resnet); mlp is always 4 Dense layers

runner:
  num_envs: 1024              # robots; the paper trains 4000 on a GPU (profile `paper`)
  iterations: 1500            # total iterations (--iterations); --resume continues up to this number
  seed: 0                     # torch + env seed (--seed)
  device: auto                # auto = cuda if available, else cpu (--device)
  run_root: runs              # run folders runs/<YYYYmmdd-HHMMSS>-<variant>/ (--run-dir sets one explicitly)
  save_interval: 50           # iterations between checkpoints (the last one is always saved)
  pc_corr_interval: 25        # iterations between student/teacher PC-correlation logs (needs evaluate.py)
  pc_corr_samples: 4096       # rollout samples used for the PC-correlation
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
