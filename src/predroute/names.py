"""The names that config fields accept, in a module that imports nothing heavy.

`predroute.interfaces` and `predroute.routing` own these ideas and re-export the names; they live here
so that building a config (and so checking every command-line flag, issue 18) needs no torch import:
`predroute train forecast --gamma nan` answers in a fraction of a second instead of several.
"""

READOUT_SITES = ("vision", "special", "aligned")  # where the forecast head reads (predroute.interfaces)
SPECIAL_INDEX = ("learned", "native", "anchored")  # RoPE index of the special tokens (predroute.interfaces)
ROUTES = ("native", "block", "shuffle", "pool16", "pool4", "pool1")  # backward routes (predroute.routing)
