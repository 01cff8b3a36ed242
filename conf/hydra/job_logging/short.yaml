# Short console logs (message only); the full log with times goes to the run folder.
version: 1
formatters:
  short:
    format: "%(message)s"
  full:
    format: "[%(asctime)s][%(name)s][%(levelname)s] %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: short
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: full
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
