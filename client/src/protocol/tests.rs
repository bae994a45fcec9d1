use super::*;

fn good_header() -> FrameHeader {
    FrameHeader {
        pixel_format: PixelFormat::Rgb8.to_wire(),
        width: 4,
        height: 2,
        row_stride_bytes: 12,
        right_offset_bytes: 24,
        ..FrameHeader::default()
    }
}

fn stream() -> StreamName {
    StreamName::new("cam0").expect("valid name")
}

#[test]
fn accepts_a_consistent_frame() {
    let geometry = validate_frame(&good_header(), 48, &stream(), &FrameLimits::default())
        .expect("valid frame");
    assert_eq!(geometry.right_offset_bytes, 24);
    assert_eq!(geometry.image_bytes(), 24);
}

#[test]
fn names_each_problem() {
    let limits = FrameLimits {
        max_width: 8,
        max_height: 8,
    };
    let cases: Vec<(FrameHeader, usize, u32)> = vec![
        (
            FrameHeader {
                protocol_version: 9,
                ..good_header()
            },
            48,
            1,
        ),
        (
            FrameHeader {
                width: 0,
                ..good_header()
            },
            48,
            2,
        ),
        (
            FrameHeader {
                width: 9,
                row_stride_bytes: 27,
                ..good_header()
            },
            48,
            3,
        ),
        (
            FrameHeader {
                pixel_format: 77,
                ..good_header()
            },
            48,
            4,
        ),
        (
            FrameHeader {
                row_stride_bytes: 11,
                ..good_header()
            },
            48,
            5,
        ),
        (good_header(), 40, 6),
        (
            FrameHeader {
                right_offset_bytes: 20,
                ..good_header()
            },
            40,
            7,
        ),
        (
            FrameHeader {
                flags: 0x10,
                ..good_header()
            },
            48,
            8,
        ),
        (
            FrameHeader {
                stream: write_padded("other"),
                ..good_header()
            },
            48,
            9,
        ),
    ];
    for (header, len, code) in cases {
        let err = validate_frame(&header, len, &stream(), &limits).expect_err("invalid");
        assert_eq!(err.code(), code, "{err}");
        assert!(!err.to_string().is_empty());
    }
}

#[test]
fn stream_names_follow_the_rule() {
    assert!(StreamName::new("cam_0-left.x").is_ok());
    assert!(StreamName::new("").is_err());
    assert!(StreamName::new("a/b").is_err());
    assert!(StreamName::new(&"x".repeat(32)).is_err());
    let name = stream();
    assert_eq!(
        stream_of_service(&name.status_service(), "status"),
        Some(name)
    );
}

#[test]
fn overwritten_sequences_are_the_open_interval_below_the_sequence() {
    let answer = |sequence, taken_sequence_delta| DisparityHeader {
        sequence,
        taken_sequence_delta,
        ..DisparityHeader::default()
    };
    assert_eq!(answer(5, 0).overwritten_sequences(), 5..5);
    assert_eq!(answer(5, 1).overwritten_sequences(), 5..5);
    assert_eq!(answer(5, 5).overwritten_sequences(), 1..5);
    assert_eq!(answer(10, 3).overwritten_sequences(), 8..10);
    // A header that claims more than the sequence allows stays in range.
    assert_eq!(answer(2, 9).overwritten_sequences(), 0..2);
    assert_eq!(answer(0, 9).overwritten_sequences(), 0..0);
    let far = answer(u64::MAX, u32::MAX).overwritten_sequences();
    assert_eq!(far.end - far.start, u64::from(u32::MAX) - 1);
}

#[test]
fn padded_text_round_trips_and_truncates() {
    let field: [u8; 2] = write_padded("héllo");
    assert_eq!(read_padded(&field), "h");
    let mut header = DisparityHeader::default();
    header.set_message("bad stride");
    assert_eq!(header.message_text(), "bad stride");
}
