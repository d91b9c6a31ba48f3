//! Lease ids that prove which unit they are for.
//!
//! A lease id is `l_<unit hex>_<nonce, 16 hex><tag, 32 hex>_<job id>`: the
//! tag is the first 128 bits of a keyed BLAKE3 hash of the job id, unit and
//! nonce under the data folder's lease key ([`crate::farm::store::Store::lease_key`]).
//! So a result or heartbeat for a lease the scheduler no longer holds
//! (expired, ended, or issued before a restart) still names its unit beyond
//! doubt, and DESIGN section 4's rule "an expired lease whose unit is still
//! open is still accepted" needs no record of dead leases: the scheduler keeps
//! only live ones. Nobody without the key can make up a lease for a unit.
//! The nonce only makes every lease of one unit distinct.

/// Key of the lease tags: 32 bytes, secret to the coordinator.
pub type LeaseKey = [u8; 32];

const TAG_HEX: usize = 32;
const NONCE_HEX: usize = 16;

fn tag(key: &LeaseKey, job_id: &str, unit: u32, nonce: u64) -> [u8; 16] {
    let mut h = blake3::Hasher::new_keyed(key);
    h.update(job_id.as_bytes());
    h.update(&[0]);
    h.update(&unit.to_le_bytes());
    h.update(&nonce.to_le_bytes());
    let mut out = [0u8; 16];
    out.copy_from_slice(&h.finalize().as_bytes()[..16]);
    out
}

fn push_hex(s: &mut String, bytes: &[u8]) {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    for b in bytes {
        s.push(char::from(HEX[usize::from(b >> 4)]));
        s.push(char::from(HEX[usize::from(b & 15)]));
    }
}

/// The id of lease `nonce` on unit `unit` of job `job_id`.
pub fn mint(key: &LeaseKey, job_id: &str, unit: u32, nonce: u64) -> String {
    let mut s = String::with_capacity(2 + 9 + NONCE_HEX + TAG_HEX + 1 + job_id.len());
    s.push_str("l_");
    s.push_str(&format!("{unit:x}_"));
    push_hex(&mut s, &nonce.to_be_bytes());
    push_hex(&mut s, &tag(key, job_id, unit, nonce));
    s.push('_');
    s.push_str(job_id);
    s
}

fn unhex(s: &str, out: &mut [u8]) -> Option<()> {
    let b = s.as_bytes();
    if b.len() != 2 * out.len() {
        return None;
    }
    let nib = |c: u8| match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    };
    for (o, pair) in out.iter_mut().zip(b.chunks_exact(2)) {
        *o = nib(pair[0])? << 4 | nib(pair[1])?;
    }
    Some(())
}

/// The job id and unit `id` was minted for under `key`, or `None` if it was
/// not minted under this key (made up, altered, or from another farm). Only
/// the exact string [`mint`] made opens: the scheduler keys its records by
/// the id, so one lease must not have two spellings.
pub fn open<'a>(key: &LeaseKey, id: &'a str) -> Option<(&'a str, u32)> {
    // Byte offsets below are character boundaries only in ASCII.
    if !id.is_ascii() {
        return None;
    }
    let rest = id.strip_prefix("l_")?;
    let (unit_hex, rest) = rest.split_once('_')?;
    let lower_hex = |s: &str| s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
    if unit_hex.is_empty()
        || unit_hex.len() > 8
        || !lower_hex(unit_hex)
        || unit_hex.starts_with('0') && unit_hex != "0"
    {
        return None;
    }
    let unit = u32::from_str_radix(unit_hex, 16).ok()?;
    let (mac, job_id) = rest.split_at_checked(NONCE_HEX + TAG_HEX)?;
    let job_id = job_id.strip_prefix('_')?;
    let mut nonce = [0u8; 8];
    unhex(&mac[..NONCE_HEX], &mut nonce)?;
    let mut got = [0u8; 16];
    unhex(&mac[NONCE_HEX..], &mut got)?;
    let want = tag(key, job_id, unit, u64::from_be_bytes(nonce));
    ct_eq(&want, &got).then_some((job_id, unit))
}

/// Whether tags `a` and `b` are equal, compared without an early exit
/// (but for their lengths, which are fixed), so the time taken says
/// nothing about how much of a guess was right.
fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// Tag of worker id `nonce`: its own domain (a leading 0xff byte, which no
/// job id has), so no worker tag is a lease tag.
fn worker_tag(key: &LeaseKey, nonce: &[u8; 8]) -> [u8; 8] {
    let mut h = blake3::Hasher::new_keyed(key);
    h.update(&[0xff]);
    h.update(b"worker");
    h.update(nonce);
    let mut out = [0u8; 8];
    out.copy_from_slice(&h.finalize().as_bytes()[..8]);
    out
}

/// A worker id, `w_<nonce, 16 hex><tag, 16 hex>`: the coordinator can tell
/// its own workers' ids (made under this data folder's key) after a restart
/// without having kept them, and a worker registered with another farm, or
/// under another renderer (the key is replaced then, see
/// [`crate::farm::store::Store::open`]), is told to register again.
/// The tag tells ids apart; the worker token is what guards the endpoints.
pub fn mint_worker(key: &LeaseKey, nonce: u64) -> String {
    let nonce = nonce.to_be_bytes();
    let mut s = String::with_capacity(2 + 32);
    s.push_str("w_");
    push_hex(&mut s, &nonce);
    push_hex(&mut s, &worker_tag(key, &nonce));
    s
}

/// Whether `id` is a worker id [`mint_worker`] made under `key`.
pub fn is_worker(key: &LeaseKey, id: &str) -> bool {
    let Some(hex) = id.strip_prefix("w_") else {
        return false;
    };
    if !hex.is_ascii() || hex.len() != 32 {
        return false;
    }
    let (mut nonce, mut got) = ([0u8; 8], [0u8; 8]);
    if unhex(&hex[..16], &mut nonce).is_none() || unhex(&hex[16..], &mut got).is_none() {
        return false;
    }
    ct_eq(&worker_tag(key, &nonce), &got)
}

#[cfg(test)]
mod tests {
    use super::*;

    const KEY: LeaseKey = [7; 32];

    #[test]
    fn a_minted_id_opens_to_its_job_and_unit() {
        for (job, unit, nonce) in [
            ("job_0a1b", 0, 0),
            ("job_x_y", 17, 99),
            ("j", u32::MAX, u64::MAX),
        ] {
            let id = mint(&KEY, job, unit, nonce);
            assert_eq!(open(&KEY, &id), Some((job, unit)), "{id}");
        }
        assert_ne!(mint(&KEY, "j", 1, 1), mint(&KEY, "j", 1, 2));
    }

    #[test]
    fn altered_foreign_or_made_up_ids_do_not_open() {
        let id = mint(&KEY, "job_1", 5, 42);
        assert_eq!(open(&[8; 32], &id), None, "another key");
        // Every single-character change fails.
        for i in 0..id.len() {
            for c in ['0', '1', 'f', '_', 'x'] {
                let mut b = id.clone().into_bytes();
                if b[i] == c as u8 {
                    continue;
                }
                b[i] = c as u8;
                let s = String::from_utf8(b).expect("ascii");
                assert_eq!(open(&KEY, &s), None, "{s}");
            }
        }
        // The same tag on another unit or job.
        let forged = id.replacen("l_5_", "l_6_", 1);
        assert_eq!(open(&KEY, &forged), None);
        // Other spellings of the same unit and nonce.
        let big = mint(&KEY, "job_1", 0xab, 42);
        for alt in [
            big.replacen("l_ab_", "l_AB_", 1),
            big.replacen("l_ab_", "l_+ab_", 1),
            big.replacen("l_ab_", "l_0ab_", 1),
            big.to_uppercase(),
        ] {
            assert_eq!(open(&KEY, &alt), None, "{alt}");
        }
        // Multi-byte characters where the hex fields are cut (must not panic).
        let cut = format!("l_5_{}\u{e9}{}_job_1", "0".repeat(15), "0".repeat(31));
        assert_eq!(open(&KEY, &cut), None);
        assert_eq!(open(&KEY, &format!("{id}x")), None);
        for s in [
            "",
            "l_",
            "l_5_",
            "l_nope",
            "nope",
            "l_05_",
            &id[..id.len() - 1],
        ] {
            assert_eq!(open(&KEY, s), None, "{s}");
        }
    }

    #[test]
    fn worker_ids_are_known_under_their_key_only() {
        let id = mint_worker(&KEY, 3);
        assert!(is_worker(&KEY, &id), "{id}");
        assert_eq!(id.len(), 34);
        assert_ne!(mint_worker(&KEY, 4), id);
        assert!(!is_worker(&[8; 32], &id), "another key");
        for i in 0..id.len() {
            let mut b = id.clone().into_bytes();
            b[i] = if b[i] == b'0' { b'1' } else { b'0' };
            let s = String::from_utf8(b).expect("ascii");
            assert!(!is_worker(&KEY, &s), "{s}");
        }
        for s in [
            "",
            "w_",
            "w_nope",
            &id.to_uppercase(),
            &format!("{id}0"),
            &id[..33],
        ] {
            assert!(!is_worker(&KEY, s), "{s}");
        }
        // Multi-byte characters must not panic at the cut.
        assert!(!is_worker(
            &KEY,
            &format!("w_{}\u{e9}{}", "0".repeat(15), "0".repeat(15))
        ));
    }
}
