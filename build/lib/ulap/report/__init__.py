"""Figures, report sections, rendering and verification, and the audit of the paper's claims."""
