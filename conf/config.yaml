# HELSA: the root of the Hydra config tree (schemas: helsa_torchrl/config.py, `base_config`).
#   python -m helsa_torchrl.train +experiment=quickstart            # one run
#   python -m helsa_torchrl.train +experiment=smoke env.fov=9        # any field can be overridden
#   python -m helsa_torchrl.evaluate checkpoint=runs/.../last.pt     # evaluation
# Unknown keys and wrong types fail while composing; ranges are checked by config.validate(). Every
# field and its default lives in the schema (helsa_torchrl/config.py, TrainConfig); print the composed
# values with `python -m helsa_torchrl.train --cfg job`.
defaults:
  - base_config
  - env: default
  - algorithm: helsa
  - model: default
  - _self_

hydra:
  job:
    chdir: false  # version_base 1.3 keeps the working directory; runs read their folder from HydraConfig
    config:
      override_dirname:
        exclude_keys: [experiment]
  run:
    dir: runs/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: runs/${name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
