# openapi-python-client's configuration for exotune's API (docs/device-channel.md, "The OpenAPI
# contract and generated clients"): the generator reads only JSON, text/* and
# application/octet-stream bodies, so the file downloads are read as bytes (Parquet, PDF) and
# the audit log's JSON lines as text.
project_name_override: exotune-client
package_name_override: exotune_client
content_type_overrides:
  application/vnd.apache.parquet: application/octet-stream
  application/pdf: application/octet-stream
  application/x-ndjson: text/plain
