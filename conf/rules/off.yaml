# @package env.rules
# No rule filter (the default).
