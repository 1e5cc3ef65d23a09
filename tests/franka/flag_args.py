"""The franka tests' command lines: one flag list with some flags set to other values."""


def replaced(args: list[str], flags: list[str]) -> list[str]:
  """``args`` with each ``flags`` pair (``--flag value``) set: replaced where given, else added."""
  args = list(args)
  for i in range(0, len(flags), 2):
    if flags[i] in args:
      args[args.index(flags[i]) + 1] = flags[i + 1]
    else:
      args += flags[i:i + 2]
  return args
