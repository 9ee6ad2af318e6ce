"""Offline expert: references, CasADi NMPC, tube, sensitivities, imitation learning."""
