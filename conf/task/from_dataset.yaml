# Your own recorded transitions, no simulator:
#   python -m pipeline task=from_dataset data.path=FILE.parquet model.sigma2=... model.w_min=... model.gamma=...
# The model widths depend on the scale of your observations, so they are required here.
# A .parquet is our dataset format, or a plain Parquet with the documented columns (defaults
# inferred, one warning). A Minari dataset: python -m pipeline.data.dataset from-minari NAME OUT.parquet.
#
# An .mcap log (JSON or ROS 2 CDR) is read by pipeline.data.mcap_io.import_mcap with the keys of
# data.mcap (empty by default: add each with +data.mcap.KEY=VALUE; docs/datasets.md, section 3):
#   observation      sources of y: "TOPIC:FIELD", {topic, field|fields, scale, offset, alignment,
#                    timestamp} or a list; concatenated. Default /observation:values (our export).
#                    Field paths: joints.0.position, position[0:3], velocity[1], joints.position,
#                    by name: position[name=shoulder,elbow] (JointState), joints[name=elbow].position.
#                    The first source's topic is the clock (readings in event mode, episodes).
#   action           sources of u (concatenated). Default /command:values.
#   cost             sources of j (summed; scale: -1 turns a reward into a cost). Default /cost:value.
#   sample_period    null = event mode (one reading per clock message; the command is the first
#                    in [t_n, t_n+1) else the held one); seconds = grid mode (every source read at
#                    t_0 + k * sample_period of each episode).
#   alignment        zoh (default, zero-order hold: the last message at or before t) | linear
#                    (interpolated between the messages around t, no extrapolation).
#   episode          null | "TOPIC" (each message starts an episode) | "TOPIC:FIELD" (a new episode
#                    where the value changes).
#   episode_gap      seconds; a pause of the clock longer than this starts an episode
#                    (default 5 x its median message period).
#   terminated       null | "TOPIC:FIELD" flag: terminal when it turns true at t_n+1.
#   timestamp        log (default) | publish | a field path such as header.stamp.
#   time_tolerance   seconds (default 1e-6): a message this close after a sample time counts as at it.
#   episode_field, time_field, terminated_field   per-message fields used when every message has
#                    them (defaults episode, time, terminated: our own export).
#   observation_topic/_field, action_topic/_field, cost_topic/_field   the one-source form.
# Example (a ROS 2 bag):
#   python -m pipeline task=from_dataset data.path=log.mcap model.sigma2=0.125 model.w_min=0.03 \
#     model.gamma=0.85 '+data.mcap.observation=["/joint_states:position[0]","/joint_states:velocity[0]"]' \
#     '+data.mcap.action={topic: /arm/command, field: data, offset: 0.002}' \
#     +data.mcap.cost=/task/cost:data +data.mcap.sample_period=0.025
name: from_dataset
source: dataset
system: null
params: {}
data:
  n_episodes: null  # not used: every episode of the file is used
  n_steps: null
  hold: null
model:
  sigma2: ???
  w_min: ???
  gamma: ???
  gamma_period: null
eval:
  duration: null    # no simulator: offline diagnostics only
