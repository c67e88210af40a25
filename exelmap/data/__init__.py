"""Reading AV2 / TbV logs and converting them into exelmap datasets."""
