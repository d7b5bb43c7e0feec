"""The buffer D_M: disturbance processes, batched collection, the TorchRL buffer and its HDF5 file."""
