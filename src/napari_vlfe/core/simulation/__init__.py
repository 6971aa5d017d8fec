"""Simulation: what a mask does in a sample, with only the optical effects a scene declares.

scene (spheres or drawn labels, both sides, the mask, the effects; JSON files) -> engine (transport
through the shared traversal, attenuation, diffraction, scattering, misalignment, re-recording
through the imaging forward model, camera noise) ; samples (synthetic samples with a known answer).

May import: every other core subpackage.
"""
