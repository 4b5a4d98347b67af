"""A client for the Azurite blob emulator in the fleet tests (azure-storage-blob, with the
emulator's well-known account), talking to $AZURITE_BLOB_STORAGE_URL.

usage: azure_blob.py mkcontainer NAME | put CONTAINER BLOB FILE | get CONTAINER BLOB FILE
       | list CONTAINER [PREFIX]   (prints the blob names as a JSON list)
"""
import json
import os
import sys

from azure.storage.blob import BlobServiceClient

# Azurite's documented development account.
ACCOUNT = "devstoreaccount1"
KEY = "Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw=="


def main():
    url = os.environ["AZURITE_BLOB_STORAGE_URL"].rstrip("/")
    svc = BlobServiceClient.from_connection_string(
        f"DefaultEndpointsProtocol=http;AccountName={ACCOUNT};AccountKey={KEY};BlobEndpoint={url}/{ACCOUNT};")
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "mkcontainer":
        svc.create_container(args[0])
    elif cmd == "put":
        with open(args[2], "rb") as f:
            svc.get_container_client(args[0]).upload_blob(args[1], f, overwrite=True)
    elif cmd == "get":
        with open(args[2], "wb") as f:
            f.write(svc.get_container_client(args[0]).download_blob(args[1]).readall())
    elif cmd == "list":
        prefix = args[1] if len(args) > 1 else None
        print(json.dumps(sorted(b.name for b in svc.get_container_client(args[0]).list_blobs(name_starts_with=prefix))))
    else:
        sys.exit(f"unknown command {cmd}")


if __name__ == "__main__":
    main()
