//! Byte-pair merging of one pre-tokenized piece, as Hugging Face `tokenizers`' BPE model
//! (`Word::merge_all`): start from one symbol per byte, repeatedly apply the merge of lowest rank
//! among adjacent pairs (leftmost first on equal rank) until none applies. With merges recovered
//! from tiktoken ranks this is tiktoken's `byte_pair_merge` too. Pending merges live in a binary
//! heap whose entries go stale instead of being removed, so a piece of n bytes costs
//! O(n log n) and never more than 3n heap entries (n−1 initial pairs, two per merge).

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};

const NONE: u32 = u32::MAX;

/// (left id, right id) → (rank, merged id), both packed into a u64.
pub type PairMap = HashMap<u64, u64, BuildHasherDefault<PairHasher>>;

/// A multiplicative hash for the packed u64 pair keys (the map is built from a local file at
/// open, so flooding resistance buys nothing and SipHash would cost a third of encode time).
#[derive(Default)]
pub struct PairHasher(u64);

impl Hasher for PairHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(5) ^ b as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (x ^ (x >> 29)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        self.0 ^= self.0 >> 32;
    }
}

#[inline]
pub fn key(a: u32, b: u32) -> u64 {
    ((a as u64) << 32) | b as u64
}

#[derive(Clone, Copy, Default)]
pub struct Sym {
    id: u32,   // NONE once merged into its left neighbour
    prev: u32, // NONE at the start
    next: u32, // NONE at the end
}

/// The per-piece buffers (allocated at open through [`super::Scratch`]).
pub struct BpeScratch {
    pub sym: Vec<Sym>,                  // [n] one piece's symbols
    pub heap: BinaryHeap<Reverse<u64>>, // [≤ 3n] rank << 32 | position
}

impl BpeScratch {
    pub fn with_capacity(n: usize) -> BpeScratch {
        BpeScratch { sym: Vec::with_capacity(n), heap: BinaryHeap::with_capacity(n.saturating_mul(3)) }
    }
    pub fn bytes_for(n: usize) -> usize {
        n.saturating_mul(std::mem::size_of::<Sym>() + 3 * 8)
    }
}

/// Merges `piece` (≥ 1 byte); emits the ids in order.
pub fn merge(piece: &[u8], byte_id: &[u32; 256], merges: &PairMap, s: &mut BpeScratch, emit: &mut impl FnMut(u32)) {
    if piece.len() == 1 {
        emit(byte_id[piece[0] as usize]);
        return;
    }
    let n = piece.len();
    let sym = &mut s.sym;
    let heap = &mut s.heap;
    sym.clear();
    heap.clear();
    for (i, &b) in piece.iter().enumerate() {
        let prev = if i == 0 { NONE } else { i as u32 - 1 };
        let next = if i + 1 == n { NONE } else { i as u32 + 1 };
        sym.push(Sym { id: byte_id[b as usize], prev, next });
    }
    let push = |heap: &mut BinaryHeap<Reverse<u64>>, a: u32, b: u32, pos: u32| {
        if let Some(&v) = merges.get(&key(a, b)) {
            heap.push(Reverse(((v >> 32) << 32) | pos as u64));
        }
    };
    for i in 0..n - 1 {
        push(heap, sym[i].id, sym[i + 1].id, i as u32);
    }
    while let Some(Reverse(k)) = heap.pop() {
        let (rank, pos) = ((k >> 32) as u32, k as u32 as usize);
        let s0 = sym[pos];
        if s0.id == NONE || s0.next == NONE {
            continue;
        }
        let nx = s0.next as usize;
        let Some(&v) = merges.get(&key(s0.id, sym[nx].id)) else { continue };
        if (v >> 32) as u32 != rank {
            continue; // stale: a neighbour changed since this entry was pushed
        }
        let after = sym[nx].next;
        sym[pos].id = v as u32;
        sym[pos].next = after;
        sym[nx].id = NONE;
        if after != NONE {
            sym[after as usize].prev = pos as u32;
            push(heap, sym[pos].id, sym[after as usize].id, pos as u32);
        }
        if s0.prev != NONE {
            push(heap, sym[s0.prev as usize].id, sym[pos].id, s0.prev);
        }
    }
    let mut i = 0u32;
    while i != NONE {
        let s0 = sym[i as usize];
        emit(s0.id);
        i = s0.next;
    }
}
