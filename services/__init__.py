"""cofuse's services and tools, one package each, all reached through the `cofuse` command."""
