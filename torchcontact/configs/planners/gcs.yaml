# GCS alone, open loop (torchcontact plan): contact modes of a polygonal object through a Graph of
# Convex Sets, rounded to a plan, with its relaxed bound and gap (GCSConfig's defaults).
name: gcs
gcs: {}
