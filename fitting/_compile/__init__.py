"""The fit's compile layer: the jitted programs, the method variants they are compiled with, and the
stored (sealed) programs that spare later processes the compile."""
