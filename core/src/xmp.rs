//! The camera's attitude from a photo's own metadata: the XMP packet of a JPEG (APP1,
//! `http://ns.adobe.com/xap/1.0/`) as DJI drones write it, `drone-dji:GimbalPitchDegree` and
//! `drone-dji:GimbalRollDegree` (the gimbal's attitude against the horizon, as attributes of the
//! `rdf:Description` or as elements), turned into an attitude prior of the localizer.
//!
//! Conventions: DJI's gimbal pitch is 0 at the horizon and -90 looking straight down, so the tilt
//! below the horizon is -pitch; its roll is positive with the camera's right side down, as the
//! localizer's roll (`Pose::roll_deg`: the image x axis turned towards image down).

use std::path::Path;

use quick_xml::events::Event;

use crate::localize::AttitudePrior;
use crate::Error;

/// The 1-sigma angle claimed for an attitude read from a photo when none is given: a stabilised
/// gimbal's reported angle against the horizon is good to about a degree, the drone's own attitude
/// estimate under it (and a mount that is not square) to a few; 3 deg covers both.
pub const PHOTO_ATTITUDE_SIGMA_DEG: f64 = 3.0;

/// The gimbal's (pitch, roll) in degrees from the XMP packet of a JPEG file's bytes; `None` when
/// the file has no XMP packet or the packet has no gimbal pitch (roll 0 when only the pitch is
/// given). Errors only for a packet that names a gimbal angle that is not a finite number.
pub fn gimbal_angles(jpeg: &[u8]) -> Result<Option<(f64, f64)>, Error> {
    let Some(xml) = xmp_packet(jpeg) else {
        return Ok(None);
    };
    let (mut pitch, mut roll) = (None, None);
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut in_element: Option<&'static str> = None;
    let number = |name: &str, v: &str| -> Result<f64, Error> {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| Error::Image(format!("XMP {name} is not a number: {v:?}")))
    };
    loop {
        match reader.read_event() {
            Ok(Event::Start(e)) | Ok(Event::Empty(e)) => {
                for a in e.attributes().flatten() {
                    let key = a.key.local_name();
                    if let Some(name) = angle_name(key.as_ref()) {
                        let v = String::from_utf8_lossy(&a.value).to_string();
                        let x = number(name, &v)?;
                        if name == PITCH {
                            pitch = Some(x);
                        } else {
                            roll = Some(x);
                        }
                    }
                }
                in_element = angle_name(e.local_name().as_ref());
            }
            Ok(Event::Text(t)) => {
                if let Some(name) = in_element.take() {
                    let v = String::from_utf8_lossy(t.as_ref()).to_string();
                    let x = number(name, &v)?;
                    if name == PITCH {
                        pitch = Some(x);
                    } else {
                        roll = Some(x);
                    }
                }
            }
            Ok(Event::End(_)) => in_element = None,
            Ok(Event::Eof) | Err(_) => break,
            _ => {}
        }
    }
    Ok(pitch.map(|p| (p, roll.unwrap_or(0.0))))
}

const PITCH: &str = "GimbalPitchDegree";
const ROLL: &str = "GimbalRollDegree";

fn angle_name(local: &[u8]) -> Option<&'static str> {
    match local {
        b"GimbalPitchDegree" => Some(PITCH),
        b"GimbalRollDegree" => Some(ROLL),
        _ => None,
    }
}

/// The attitude prior of a photo file from its XMP gimbal angles, with `sigma_deg`; `None` when
/// the photo carries none.
pub fn photo_attitude(path: &Path, sigma_deg: f64) -> Result<Option<AttitudePrior>, Error> {
    use std::io::Read;
    // The packet sits in the header segments: read the first MiB, the whole file only when the
    // header runs past it (the image itself is read again by the localizer).
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = Vec::new();
    file.take(HEAD_BYTES)
        .read_to_end(&mut head)
        .map_err(|e| Error::io(path, e))?;
    let named = |e: Error| match e {
        Error::Image(m) => Error::Image(format!("{}: {m}", path.display())),
        e => e,
    };
    let mut angles = gimbal_angles(&head).map_err(named)?;
    if angles.is_none() && head.len() as u64 == HEAD_BYTES {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        angles = gimbal_angles(&bytes).map_err(named)?;
    }
    Ok(angles.map(|(pitch, roll)| AttitudePrior {
        tilt_deg: -pitch,
        roll_deg: roll,
        sigma_deg,
    }))
}

/// How much of a photo is read first for its XMP packet.
const HEAD_BYTES: u64 = 1 << 20;

/// The XMP packet of a JPEG: the first APP1 segment headed by the XMP namespace, as text.
fn xmp_packet(jpeg: &[u8]) -> Option<&str> {
    const HEAD: &[u8] = b"http://ns.adobe.com/xap/1.0/\0";
    if jpeg.get(..2) != Some(&[0xFF, 0xD8]) {
        return None;
    }
    let mut i = 2;
    // Marker segments up to the start of scan: FF xx, then a big-endian length that counts itself.
    while i + 4 <= jpeg.len() && jpeg[i] == 0xFF {
        let marker = jpeg[i + 1];
        if marker == 0xDA || marker == 0xD9 {
            break;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if len < 2 {
            return None;
        }
        let body = jpeg.get(i + 4..i + 2 + len)?;
        if marker == 0xE1 && body.starts_with(HEAD) {
            return std::str::from_utf8(&body[HEAD.len()..]).ok();
        }
        i += 2 + len;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A JPEG's first segments with an APP1 XMP packet holding `xmp` (no image data needed).
    fn with_xmp(xmp: &str) -> Vec<u8> {
        let mut body = b"http://ns.adobe.com/xap/1.0/\0".to_vec();
        body.extend_from_slice(xmp.as_bytes());
        let mut out = vec![0xFF, 0xD8];
        // An EXIF-like APP1 first, as cameras write it: skipped.
        out.extend_from_slice(&[0xFF, 0xE1, 0x00, 0x08]);
        out.extend_from_slice(b"Exif\0\0");
        out.extend_from_slice(&[0xFF, 0xE1]);
        out.extend_from_slice(&((body.len() + 2) as u16).to_be_bytes());
        out.extend_from_slice(&body);
        out.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x02, 0xFF, 0xD9]);
        out
    }

    #[test]
    fn dji_attributes_and_elements_are_read() {
        let attrs = r#"<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
            <rdf:Description rdf:about="DJI Meta Data" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"
              drone-dji:GimbalRollDegree="+0.20" drone-dji:GimbalYawDegree="-93.60"
              drone-dji:GimbalPitchDegree="-89.90" drone-dji:FlightPitchDegree="+2.10"/></rdf:RDF></x:xmpmeta>"#;
        assert_eq!(
            gimbal_angles(&with_xmp(attrs)).expect("parsed"),
            Some((-89.9, 0.2))
        );
        let elements = r#"<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
            <rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/">
            <drone-dji:GimbalPitchDegree>-45.0</drone-dji:GimbalPitchDegree>
            <drone-dji:GimbalRollDegree>-1.5</drone-dji:GimbalRollDegree></rdf:Description></rdf:RDF></x:xmpmeta>"#;
        assert_eq!(
            gimbal_angles(&with_xmp(elements)).expect("parsed"),
            Some((-45.0, -1.5))
        );
    }

    #[test]
    fn photos_without_a_gimbal_angle_have_no_prior_and_a_bad_angle_is_an_error() {
        assert_eq!(gimbal_angles(b"not a jpeg").expect("none"), None);
        let other =
            r#"<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:Description xmp:Rating="3"/></x:xmpmeta>"#;
        assert_eq!(gimbal_angles(&with_xmp(other)).expect("none"), None);
        let bad = r#"<rdf:Description drone-dji:GimbalPitchDegree="down"/>"#;
        let e = gimbal_angles(&with_xmp(bad)).expect_err("not a number");
        assert!(e.to_string().contains("GimbalPitchDegree"), "{e}");
    }
}
