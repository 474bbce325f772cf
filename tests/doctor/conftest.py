"""tests/doctor imports its helpers from this folder."""
