# openapi-python-client: frames and composites are files to it under this content type.
content_type_overrides:
  image/png: application/octet-stream
  image/tiff: application/octet-stream
