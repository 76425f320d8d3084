# DynaWM configuration: every hyperparameter, with units and paper references.
# Override any value from the CLI: python train.py --set env.rewards.scales.orientation=-5.0
# Unknown keys are errors.

env:
  # (filled in by env.py author)

algorithm:
  # (filled in by dynawm.py author)

policy:
  # (filled in by networks.py author)

runner:
  # (filled in by train.py author)
