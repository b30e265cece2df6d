"""Exit codes of `edgempc` (the README lists them)."""

EXIT_CONFIG = 2  # a user error: a setting, a flag, an address, a key file (one line says which)
EXIT_FLIGHT = 3  # the mission was not completed (the edge says why)
EXIT_OUTPUT = 4  # flown, but a log or a report file could not be written (e.g. disk full)
EXIT_PROCESS = 5  # `fly`: a child process (the vehicle or the edge) died; the message names it
