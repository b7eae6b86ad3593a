"""The onboard policy: SV-Net, its history features, weights I/O and the runtime wrapper."""
