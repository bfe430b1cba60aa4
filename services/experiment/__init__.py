"""`gspl experiment`: a grid of runs (methods x max heights x seeds x variants) from a TOML
file, its cost at measured rates, and a resumable runner with progress."""
