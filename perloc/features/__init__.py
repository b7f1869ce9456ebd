"""Image representations: rootSIFT, visual vocabularies, tf-idf BOW, Fisher vectors."""
