"""`hil analyze` in parts: reading (trace and truth files), decoding (receive checks, assembled
samples), timing (bus and ECU), control (KPIs against the scenario), text (the summary).
tools/analyze.py puts them together and is the module to import."""
