//! Fuzz target: `decode_result_batch`, the framing of a worker's
//! `POST /v1/worker/results` body (peer-controlled bytes).
//!
//! Contract: any body ends in an error or in 1 to `MAX_BATCH` items that
//! `encode_result_batch` frames back to exactly the same bytes (so a body
//! has one reading, and nothing after the last item is dropped unseen), and
//! whose framed lengths add up to the body's. Panics, aborts, timeouts and
//! out-of-memory are findings. Each item's result bytes are the
//! `decode_tile` target's input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use portalfarm::farm::protocol::{
    MAX_BATCH, decode_result_batch, encode_result_batch, encode_result_batch_len, framed_item_len,
};

fuzz_target!(|data: &[u8]| {
    let Ok(items) = decode_result_batch(data) else {
        return;
    };
    assert!(!items.is_empty() && items.len() <= MAX_BATCH as usize);
    let framed: usize = items
        .iter()
        .map(|(id, d)| framed_item_len(id.len(), d.len()))
        .sum();
    let header = encode_result_batch_len(0, 0) - framed_item_len(0, 0);
    assert_eq!(header + framed, data.len());
    assert_eq!(encode_result_batch(items.iter().copied()), data);
});
