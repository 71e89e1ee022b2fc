"""Features and unaries: edge features, filter rotation and the oriented filter bank."""
