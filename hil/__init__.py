"""Hardware-in-the-loop harness: plant, virtual links, lockstep, offline runner, launcher."""
