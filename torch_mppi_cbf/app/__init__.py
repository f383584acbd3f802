"""The application layer: the command line, plotting and TensorBoard writing."""
