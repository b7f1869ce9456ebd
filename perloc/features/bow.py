"""tf-idf bag of visual words with an inverted file (thesis section 5.1.2).

An image is the histogram of its descriptors' words, weighted by idf
(``log(N / n_w)``, N database images, n_w of them containing word w),
L2-normalised. The database is a scipy CSR matrix (images x words); the
inverted file is its transpose in CSR (words x images, one posting list per
word), so that scoring a query walks only the posting lists of the query's
words and never touches a zero entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from perloc.features.vocabulary import Vocabulary


def word_counts(words: np.ndarray, n_words: int) -> np.ndarray:
    return np.bincount(words, minlength=n_words).astype(np.float32)


@dataclass
class BowEncoder:
    """``fit(word lists)`` learns ``idf_``; ``transform`` gives L2-normalised tf-idf rows."""

    vocabulary: Vocabulary

    @property
    def n_words(self) -> int:
        return int(self.vocabulary.centroids_.shape[0])

    def _counts(self, word_lists: list[np.ndarray]) -> sp.csr_matrix:
        rows, cols, vals = [], [], []
        for i, words in enumerate(word_lists):
            uniq, counts = np.unique(words, return_counts=True)
            rows.append(np.full(len(uniq), i, np.int64))
            cols.append(uniq)
            vals.append(counts.astype(np.float32))
        if not word_lists:
            return sp.csr_matrix((0, self.n_words), dtype=np.float32)
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(len(word_lists), self.n_words), dtype=np.float32)

    def fit(self, word_lists: list[np.ndarray]) -> BowEncoder:
        counts = self._counts(word_lists)
        n_images = counts.shape[0]
        df = np.bincount(counts.indices, minlength=self.n_words).astype(np.float64)
        with np.errstate(divide="ignore"):
            idf = np.log(n_images / df)
        idf[df == 0] = 0.0  # a word no database image has cannot help ranking
        self.idf_ = idf.astype(np.float32)
        return self

    def transform(self, word_lists: list[np.ndarray]) -> sp.csr_matrix:
        x = self._counts(word_lists)
        x = x @ sp.diags(self.idf_)
        x = sp.csr_matrix(x, dtype=np.float32)
        norms = np.sqrt(np.asarray(x.multiply(x).sum(axis=1)).ravel())
        x = sp.diags(1.0 / np.maximum(norms, 1e-12)).astype(np.float32) @ x
        x.sort_indices()
        return sp.csr_matrix(x, dtype=np.float32)

    def encode_descriptors(self, descriptor_lists: list[np.ndarray]) -> sp.csr_matrix:
        return self.transform([self.vocabulary.assign(d) for d in descriptor_lists])


class InvertedFile:
    """Posting lists of a tf-idf database: ``scores(q)`` = X q for sparse queries q."""

    def __init__(self, database: sp.csr_matrix) -> None:
        self.postings = sp.csr_matrix(database.T, dtype=np.float32)  # words x images
        self.n_images = database.shape[0]

    def scores(self, queries: sp.csr_matrix) -> np.ndarray:
        """(n_queries, n_images) dot products, walking only the query words' postings."""
        queries = sp.csr_matrix(queries, dtype=np.float32)
        out = np.zeros((queries.shape[0], self.n_images), np.float32)
        ptr, idx, val = self.postings.indptr, self.postings.indices, self.postings.data
        for qi in range(queries.shape[0]):
            start, end = queries.indptr[qi], queries.indptr[qi + 1]
            words, weights = queries.indices[start:end], queries.data[start:end]
            row = out[qi]
            for w, qw in zip(words, weights, strict=True):
                a, b = ptr[w], ptr[w + 1]
                if a != b:
                    row[idx[a:b]] += qw * val[a:b]  # an image is in a posting list once
        return out

    def scores_fast(self, queries: sp.csr_matrix) -> np.ndarray:
        """The same scores through one sparse product (words shared by query and image only)."""
        return np.asarray((sp.csr_matrix(queries, dtype=np.float32) @ self.postings).todense())
