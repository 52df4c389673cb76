"""The front end, layer 7 (the top one, see the README's layout): the `testudo` command (cli,
commands/), the launcher of a multi-process run and the bench. Nothing below imports it.
"""
