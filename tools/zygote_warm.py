"""Imported last by the zygote (tools.zygote.PRELOAD), in the zygote only: parse the DBC once (every
run process parses the same file; dbc.codec.load_contract caches it) and freeze what the imports
made, so a forked child's garbage collector neither scans nor touches (copies) those pages."""

import gc

from dbc.codec import load_contract

load_contract()
gc.collect()
gc.freeze()
