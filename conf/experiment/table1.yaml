# @package _global_
# Table I: the five doors, and the swing door with 7x the data, 20 trials each, in one run
# (summary.json gets one entry per row).   python -m pipeline +experiment=table1
# The door task files use the documented reading (data.hold=10, model.gamma_period=0.05);
# the paper's literal settings:  python -m pipeline +experiment=table1 data.hold=1 model.gamma_period=null
experiment: table1
tasks:
  - {task: door_pull}
  - {task: door_push}
  - {task: door_pull_closer}
  - {task: door_push_obstacle}
  - {task: door_swing}
  - {task: door_swing, label: door_swing_extra, overrides: [data.episodes_factor=7]}
