"""The dataset layer, below every step: UTM and the @UTM@ file names (naming), image
positions (positions), a dataset's tables as read (views)."""
