"""`hgcr demo-ui`: human demonstrations by clicking a grasp point and a placement point in the
camera's image (Section IV.A of the paper), recorded as an MCAP demonstration dataset."""
