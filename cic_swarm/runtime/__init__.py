"""The runtime around the step logic: clocks, the one event stream of a process, stepping modes."""
