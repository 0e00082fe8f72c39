# An image folder, scanned recursively: python -m recipes.pretrain data=folder data.root=/path/to/images
root: ???
sources: null
num_workers: 4
