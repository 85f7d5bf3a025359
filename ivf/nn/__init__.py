"""Network parts shared by IGEV-Stereo, MC-Stereo and IVF-AStereo (a part used by two models exists once)."""
