"""The `pi0_align` lerobot plugin policy: `configuration_pi0_align` (registers the type), `modeling_pi0_align`,
`processor_pi0_align`, named as lerobot names its policies so its factory finds them."""
