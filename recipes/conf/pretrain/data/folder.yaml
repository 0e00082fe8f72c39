# An image folder, scanned recursively: python -m recipes.pretrain data=folder data.root=/path/to/images
root: ???
num_workers: 4
