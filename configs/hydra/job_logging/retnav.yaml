# retnav's job logging: progress at INFO on stderr (stdout keeps the commands' JSON lines).
# hydra.verbose=true (or =[retnav.model]) turns on DEBUG; -q leaves warnings and errors only;
# hydra/job_logging=disabled silences it.
version: 1
formatters:
  simple:
    format: "[%(name)s] %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
root:
  level: INFO
  handlers: [console]
disable_existing_loggers: false
