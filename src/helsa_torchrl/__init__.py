"""TorchRL side of HELSA: networks, losses and training on top of the torch-free `mapf_regions_env`."""
