"""The engine's generator (src/engine/rng.rs): xoshiro256++ seeded through
SplitMix64. Used to reproduce Act's seeded sampling exactly."""

_M = (1 << 64) - 1


def _splitmix64(state):
    state = (state + 0x9E3779B97F4A7C15) & _M
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M
    return state, z ^ (z >> 31)


def _rotl(x, k):
    return ((x << k) | (x >> (64 - k))) & _M


class EngineRng:
    def __init__(self, seed, stream=0):
        x = (seed ^ ((stream * 0xD1342543DE82EF95) & _M)) & _M
        s = []
        for _ in range(4):
            x, v = _splitmix64(x)
            s.append(v)
        self.s = s

    def next_u64(self):
        s = self.s
        result = (_rotl((s[0] + s[3]) & _M, 23) + s[0]) & _M
        t = (s[1] << 17) & _M
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = _rotl(s[3], 45)
        return result

    def uniform(self):
        return float(self.next_u64() >> 11) * (1.0 / float(1 << 53))
