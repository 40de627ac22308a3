//! Fixed-capacity FIFOs, so that the endpoints need no allocator.

/// A FIFO of `N` values of `T`.
#[derive(Debug, Clone)]
pub struct Ring<T: Copy, const N: usize> {
    items: [Option<T>; N],
    head: usize,
    len: usize,
}

impl<T: Copy, const N: usize> Default for Ring<T, N> {
    fn default() -> Self {
        Ring::new()
    }
}

impl<T: Copy, const N: usize> Ring<T, N> {
    pub const fn new() -> Self {
        Ring {
            items: [None; N],
            head: 0,
            len: 0,
        }
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn is_full(&self) -> bool {
        self.len == N
    }
    /// Appends; gives the value back when full.
    pub fn push(&mut self, v: T) -> Result<(), T> {
        if self.len == N {
            return Err(v);
        }
        self.items[(self.head + self.len) % N] = Some(v);
        self.len += 1;
        Ok(())
    }
    /// Appends, dropping the oldest value when full.
    pub fn push_overwrite(&mut self, v: T) {
        if self.len == N {
            self.pop();
        }
        let _ = self.push(v);
    }
    pub fn pop(&mut self) -> Option<T> {
        if self.len == 0 {
            return None;
        }
        let v = self.items[self.head].take();
        self.head = (self.head + 1) % N;
        self.len -= 1;
        v
    }
    pub fn clear(&mut self) {
        while self.pop().is_some() {}
    }
    /// The i-th oldest value.
    pub fn get(&self, i: usize) -> Option<&T> {
        if i >= self.len {
            return None;
        }
        self.items[(self.head + i) % N].as_ref()
    }
}

/// A byte FIFO of capacity `N` for outgoing frames.
#[derive(Debug, Clone)]
pub struct ByteQueue<const N: usize> {
    buf: [u8; N],
    head: usize,
    len: usize,
}

impl<const N: usize> Default for ByteQueue<N> {
    fn default() -> Self {
        ByteQueue::new()
    }
}

impl<const N: usize> ByteQueue<N> {
    pub const fn new() -> Self {
        ByteQueue {
            buf: [0; N],
            head: 0,
            len: 0,
        }
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Appends all of `bytes` or nothing.
    pub fn push_all(&mut self, bytes: &[u8]) -> bool {
        if N - self.len < bytes.len() {
            return false;
        }
        for &b in bytes {
            self.buf[(self.head + self.len) % N] = b;
            self.len += 1;
        }
        true
    }
    /// Moves up to `out.len()` bytes out; returns how many.
    pub fn drain_into(&mut self, out: &mut [u8]) -> usize {
        let n = out.len().min(self.len);
        for o in out.iter_mut().take(n) {
            *o = self.buf[self.head];
            self.head = (self.head + 1) % N;
        }
        self.len -= n;
        n
    }
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }
}
